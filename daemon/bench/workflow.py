"""One guided workflow at the bench; ``calibrate``, ``verify`` and ``probe pivot`` extend it.

They do the same things in the same order: check every output path before
anything starts; connect and identify the arm; take the nominal model (a
file, or the arm's EEPROM block); make sure it counts from its home pose;
open the session (new, or resumed after checking it is this arm's and
keeping its plan's seed and the options it remembers); prompt every step the
session does not hold yet (:func:`.engine.collect`: still pedal presses,
checks at the prompt, fsync before the next prompt, undo); then finish
(solve or evaluate) and report. A failure after the collection names the
complete session and the exact command that finishes the job; Ctrl-C names
the command that continues it, every remembered option included.

A subclass says what its session plans (:meth:`Workflow.open_session`), its
steps, prompts and progress line, and what finishing means
(:meth:`Workflow.finish`, :meth:`Workflow.finish_command`). It takes typed
options built once at the command boundary and never changes them; what a
run learns (the resumed seed, the remembered outputs) it keeps beside them.
"""

from __future__ import annotations

import logging
import shlex
import time
from collections.abc import Callable
from contextlib import ExitStack
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, ClassVar

from idcmm.calibration.collect import Insertion
from idcmm.calibration.fileio import FileFormatError
from idcmm.calibration.files import read_calibration
from idcmm.calibration.model import N_JOINTS, KinematicModel
from idcmm.calibration.session import Session, SessionWriter, read_session
from idcmm.daemon.bench.arms import ArmSource, check_homed
from idcmm.daemon.bench.checks import PromptChecks, refusal_counts
from idcmm.daemon.bench.display import Display
from idcmm.daemon.bench.engine import Guide, Outcome, Phase, collect
from idcmm.daemon.bench.errors import GuideError, OperatorQuit
from idcmm.daemon.bench.options import BenchOptions, Remembered
from idcmm.daemon.bench.steps import SpatStep, Step
from idcmm.daemon.bench.timing import BenchWork, time_model_json, work_done, work_planned
from idcmm.daemon.errors import Failure, UsageError
from idcmm.daemon.outputs import check_output
from idcmm.driver.arm import ArmInfo

log = logging.getLogger(__name__)


class Workflow:
    """The shared run of a guided bench command; see the module's docstring.

    ``source`` is where the arm comes from (``None``: no arm, ``--resume``
    evaluates a complete session).
    """

    tool: ClassVar[str] = "idcmmd"
    #: What the collection counts ("insertions", "readings").
    noun: ClassVar[str] = "readings"
    #: Prefixes of the emulated run's temporary folder and of a new session's file name.
    folder_prefix: ClassVar[str] = "idcmm-"
    file_prefix: ClassVar[str] = "session-"
    #: The parameters the checks' running fit may move (:mod:`.running`; none: the model is given).
    check_free: ClassVar[tuple[int, ...]] = ()

    def __init__(self, options: BenchOptions, source: ArmSource | None, display: Display) -> None:
        self.options = options
        self.source = source
        self.display = display
        self.seed = options.seed or 0
        #: The outcome-shaping options in force: the command line over the session's.
        self.remembered = self.given()
        self.writer: SessionWriter | None = None
        self.nominal: KinematicModel | None = None
        self.nominal_source = ""
        self.steps: list[Step] = []
        self.session_path: Path | None = None
        self.workdir = Path.cwd()
        self.collected = False
        self.checks = PromptChecks(max_distance_error_mm=options.max_distance_error)
        self.guide: Guide | None = None
        #: The arm's encoder counts per revolution, for a new session's header (the solve's
        #: noise model takes each joint's resolution from them).
        self.counts_per_rev: tuple[int, ...] | None = None
        #: The plan's bench work, counted before the collection (an early stop takes less).
        self.planned: BenchWork | None = None
        #: Seconds the collection took on the clock (``None``: nothing collected in this run).
        self.collection_s: float | None = None

    @property
    def session(self) -> Session:
        assert self.writer is not None
        return self.writer.session

    @property
    def arm_flag(self) -> str:
        """How the commands it prints name this run's arm."""
        return self.source.flag if self.source is not None else ""

    @property
    def true_model(self) -> KinematicModel | None:
        return self.source.true_model if self.source is not None else None

    # ------------------------------------------------------------ subclass hooks
    def given(self) -> Remembered:
        """The outcome-shaping options the command line gives (see :class:`Remembered`)."""
        return Remembered()

    def check_args(self) -> None:
        """Refuse inconsistent options and files (:class:`GuideError`) before anything starts;
        subclasses add theirs and call this."""
        session, resume = self.options.session, self.options.resume
        mistakes = self.options.arm.emulate_mistakes
        if mistakes < 0:
            raise GuideError(f"--emulate-mistakes: expected 0 or more, got {mistakes}")
        if mistakes and self.true_model is None:
            raise GuideError("--emulate-mistakes needs --emulate (a person makes their own)")
        if self.options.arm.emulate_offset_deg is not None and self.true_model is None:
            raise GuideError("--emulate-offset-deg needs --emulate (a real arm drifts by itself)")
        if session and Path(session).exists():
            raise GuideError(f"{session} exists: continue it with --resume {session}")
        if session:
            check_output("--session", session, overwrite=False)
        if resume and not Path(resume).is_file():
            raise GuideError(f"--resume {resume}: no such session file")

    def check_outputs(self) -> None:
        """Refuse outputs that cannot be written, once the remembered options are known."""

    def prepare(self) -> None:
        """Before anything is measured (the session's folder is known): refuse every output
        that could not be written, load what finishing needs."""

    def open_session(self, path: Path, identity: dict[str, str]) -> SessionWriter:
        """Create the session with its plan, or reopen ``--resume`` (plan from its header)."""
        raise NotImplementedError

    def make_steps(self) -> list[Step]:
        """Every step of the session's plan, in prompt order (after :meth:`open_session`)."""
        raise NotImplementedError

    def phases(self) -> list[Phase]:
        """The steps in phases, each with what to report after it."""
        return [Phase(self.steps)]

    def plan_line(self) -> str:
        return f"plan: {len(self.steps)} {self.noun}"

    def prompt(self, step: Step, attempt: int) -> str:
        raise NotImplementedError

    def progress(self, outcome: Outcome) -> str | None:
        return None

    def describe_arm(self, info: ArmInfo) -> str:
        return f"arm: {info.product_name} {info.model_name} serial {info.serial} ({info.version})"

    def planning_model(self) -> KinematicModel:
        """The model the plan's joint angles come from: the true arm when emulated (its
        virtual operator needs them), else the nominal (a person needs only the places)."""
        assert self.nominal is not None
        return self.true_model or self.nominal

    def check_model(self) -> KinematicModel:
        """The model readings are checked against at the prompt (the nominal by default)."""
        assert self.nominal is not None
        return self.nominal

    def finish(self) -> int:
        """Solve or evaluate the complete session and report; returns the exit status."""
        raise NotImplementedError

    def finish_command(self) -> str:
        """The command that finishes the job from the complete session alone."""
        raise NotImplementedError

    def retake(self, take: Callable[[list[Step]], None]) -> None:
        """While the operator is still at the bench (the arm connected): take steps again that
        only the finished collection shows to be wrong, with ``take``. None by default."""

    def steps_left(self) -> list[Step]:
        """Steps the collection still has to take (a flow that stops early leaves some)."""
        return [s for s in self.steps if not s.done_in(self.session)]

    # ------------------------------------------------------------------- the run
    def execute(self) -> int:
        """:meth:`run`, every expected failure raised for ``cli.main`` to say in one line.

        Refusals before the collection are a :class:`UsageError` (exit 2: bad
        usage or configuration, an output path that cannot be written is one),
        failures after it a :class:`Failure` (exit 1) that also says how to
        finish from the session on disk. An interrupt returns 130.
        """
        try:
            return self.run()
        except (OperatorQuit, KeyboardInterrupt) as exc:
            self.display.line(self.interrupted(exc))
            return 130
        except (GuideError, FileFormatError, ValueError) as exc:
            if self.collected:
                raise Failure(str(exc), after=self._finish_hint()) from None
            raise UsageError(str(exc)) from None
        except OSError as exc:  # a disk that fills, a folder removed meanwhile
            where = f" ({exc.filename})" if exc.filename else ""
            hint = self._finish_hint() if self.collected else None
            raise Failure(f"{exc.strerror or exc}{where}", after=hint) from None

    def interrupted(self, exc: BaseException) -> str:
        """What an interrupted run says: why it stopped, and the command that continues it."""
        reason = str(exc) or "interrupted (Ctrl-C)"
        where = self.session_path
        if where is None or not where.exists():
            return f"{reason}; nothing was recorded"
        return (
            f"{reason}; everything recorded is in {where}: continue with {self.continue_command()}"
        )

    def continue_command(self) -> str:
        """The command that continues this session with this arm, every remembered option named."""
        assert self.session_path is not None
        parts = [self.tool, self.arm_flag, "--resume", shlex.quote(str(self.session_path))]
        return " ".join(p for p in (*parts, *self.remembered.flags()) if p)

    def _finish_hint(self) -> str:
        return (
            f"the session {self.session_path} is complete and safe on disk; "
            f"finish with: {self.finish_command()}"
        )

    def run(self) -> int:
        """Check, collect (unless the session is only evaluated), finish."""
        self.check_args()
        if self.options.resume:
            self.resume_options()
        self.check_outputs()
        self.session_path, self.workdir = self.paths()
        self.prepare()
        self.collect()
        self.collected = True
        return self.finish()

    def paths(self) -> tuple[Path, Path]:
        """(session file, working folder for the outputs)."""
        for given in (self.options.resume, self.options.session):
            if given:
                p = Path(given)
                return p, p.parent
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        folder = self.source.workdir(self.folder_prefix) if self.source else Path.cwd()
        return folder / f"{self.file_prefix}{stamp}.jsonl", folder

    def resume_options(self) -> None:
        """A resumed session keeps its plan's seed (the emulated operator's too) and the
        options it remembers, unless the command line gives them again."""
        assert self.options.resume is not None
        try:
            meta = read_session(self.options.resume).header.meta
        except FileFormatError:
            return  # open_session explains what is wrong with the file
        self.remembered = self.given().over(Remembered.from_json(meta.get("options")))
        try:
            seed = int(meta["plan"]["seed"])
        except (KeyError, TypeError, ValueError):
            return
        given = self.options.seed
        if given is not None and given != seed:
            raise GuideError(f"{self.options.resume} was planned with --seed {seed}, not {given}")
        self.seed = seed

    def load_nominal(self, info: ArmInfo | None) -> None:
        if self.options.nominal:
            self.nominal = read_calibration(self.options.nominal)
            self.nominal_source = self.options.nominal
        else:
            from idcmm.daemon.service.loop import calibration_from_arm

            assert info is not None
            self.nominal = calibration_from_arm(info).model
            self.nominal_source = "the arm's EEPROM parameters"

    def refuse_other_arm(self, writer: SessionWriter, identity: dict[str, str]) -> None:
        """A resumed session must be the connected arm's (closes ``writer`` if not)."""
        had = writer.session.header.arm.get("serial")
        if had is not None and had != identity.get("serial"):
            writer.close()
            raise GuideError(
                f"{writer.session.path} belongs to the arm with serial {had}; the connected arm "
                f"is serial {identity.get('serial')}: start a new session for this arm"
            )
        for w in writer.session.warnings:
            log.warning("%s", w)

    def collect(self) -> None:
        """Connect, open the session, take every step it does not hold yet."""
        assert self.session_path is not None and self.source is not None
        t0 = time.monotonic()
        with ExitStack() as stack:
            arm, info = self.source.connect(stack, self.seed)
            self.display.line(self.describe_arm(info))
            self.load_nominal(info)
            assert self.nominal is not None
            self.display.line(f"nominal model: {self.nominal_label()} ({self.nominal.digest()})")
            homed = getattr(info, "homed", None)
            check_homed(arm, self.display, home_now=self.options.arm.home, homed=homed)
            # the protocol reports a sixth encoder (none on a 5-joint arm): the model's joints
            self.counts_per_rev = tuple(int(c) for c in info.counts_per_rev[:N_JOINTS])
            self.writer = self.open_session(self.session_path, info.identity())
            stack.callback(self.writer.close)
            self.steps = self.make_steps()
            done = sum(1 for s in self.steps if s.done_in(self.session))
            verb = "resuming" if self.options.resume else "recording"
            self.display.line(
                f"{verb} {self.session_path}: {done} of {len(self.steps)} {self.noun} "
                "already recorded"
            )
            self.display.line(self.plan_line())
            self.planned = work_planned(self.steps)
            self.display.line(f"bench time planned: {self.planned.describe()}")
            self.checks.start(self.check_model(), self.check_free, self.session)
            operator = self.source.operator(self.steps, self.session)
            for mistake in self.source.mistakes:
                self.display.line(f"emulated operator will make a mistake: {mistake.describe()}")
            self.guide = collect(
                arm,
                self.writer,
                self.display,
                operator,
                self.phases(),
                prompt=self.prompt,
                progress=self.progress,
                checks=self.checks,
                settings=self.source.settings,
            )
            assert not self.steps_left()
            self.collection_s = time.monotonic() - t0
            self.display.line(self.guide.summary(len(self.steps), self.noun, self.collection_s))
            self.display.line(
                f"bench time taken: {work_done(self.session, self.steps).describe()} "
                f"({self.collection_s:.0f} s on the clock)"
            )
            counts = refusal_counts(self.session)
            if counts:
                said = ", ".join(f"{k} {n}" for k, n in counts.items())
                self.display.line(f"refused: {sum(counts.values())} ({said})")

            writer, settings = self.writer, self.source.settings

            def take_again(steps: list[Step]) -> None:
                collect(
                    arm,
                    writer,
                    self.display,
                    operator,
                    [Phase(steps)],
                    prompt=self.prompt,
                    progress=self.progress,
                    checks=self.checks,
                    settings=settings,
                )

            self.retake(take_again)

    def nominal_label(self) -> str:
        """How the start-up line names the nominal model."""
        if self.options.nominal:
            return self.options.nominal
        return "the arm's own EEPROM parameters"

    def bench_json(self) -> dict[str, Any] | None:
        """The ``--json`` report's ``bench`` section: the time model, the estimate and what it
        took, the refusals by kind, the emulated operator's mistakes and whether each was
        caught. ``None`` when this run collected nothing."""
        if self.writer is None or not self.steps:
            return None
        session = self.session
        mistakes = self.source.mistakes if self.source is not None else []
        return {
            "time_model": time_model_json(),
            "estimate": (self.planned or work_planned(self.steps)).to_json(),
            "actual": {
                **work_done(session, self.steps).to_json(),
                "clock_s": None if self.collection_s is None else round(self.collection_s, 1),
            },
            "refusals": {"total": len(session.refusals), **refusal_counts(session)},
            "mistakes": [{**m.to_json(), "caught": caught(session, m.step)} for m in mistakes],
        }

    # ------------------------------------------------------------ shared checks
    def check(self, step: Step, insertion: Insertion, session: Session) -> str | None:
        """Refuse a reading that cannot belong to its step (:mod:`.checks`)."""
        if self.checks.fit is None:
            self.checks.start(self.check_model(), self.check_free, session)
        return self.checks.check(step, insertion, session)

    @property
    def last_error_mm(self) -> float | None:
        """The last accepted pair's hole distance off D under the checking model (mm)."""
        return self.checks.last_error_mm

    def spat_prompt(self, step: SpatStep, attempt: int, *, places: int, plate_mm: float) -> str:
        """The prompt of one articulation at a conical seat (verify's test, calibrate's step)."""
        assert step.spat is not None
        again = " (again)" if attempt else ""
        head = f"{step.test_name.capitalize()}, place {step.location + 1} of {places}"
        where = ""
        if step.hole == 0:
            where = f" — put the conical seat {step.spat.describe(plate_mm=plate_mm)}"
        what = step.spat.articulations[step.hole].describe()
        return (
            f"{head}{where}\n  articulation {step.hole + 1} of {len(step.spat.articulations)}: "
            f"tip in the seat, {what}; press the pedal{again}   [other pedal or 'u': undo]"
        )


def caught(session: Session, step: Step) -> bool:
    """Whether the session refused a reading of ``step`` (a mistake made there was caught)."""
    at = (str(step.kind), step.location, step.hole)
    return any(
        (r.refused, r.location, r.articulation if r.refused == "spat" else r.hole) == at
        for r in session.refusals
    )


def command_line(*parts: str | Path | None) -> str:
    """A shell command from its parts (``None`` left out), quoted where needed."""
    return " ".join(shlex.quote(str(p)) for p in parts if p is not None and str(p) != "")
