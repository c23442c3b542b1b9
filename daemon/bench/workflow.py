"""One guided workflow at the bench; ``idcmmd calibrate`` and ``idcmmd verify`` extend it.

Both commands do the same things in the same order: check every output path
before anything starts; connect and identify the arm; take the nominal model
(a file, or the arm's EEPROM block); make sure it counts from its home pose;
open the session (new, or resumed after checking it is this arm's and
keeping its plan's seed); prompt every step the session does not hold yet
(:func:`.guide.collect`: still pedal presses, checks, fsync before the next
prompt, undo); then finish (solve or evaluate) and report. A failure after
the collection names the complete session and the exact command that
finishes the job; Ctrl-C names the command that continues it.

A subclass says what its session plans (:meth:`Workflow.open_session`), its
steps, prompts and progress line, and what finishing means
(:meth:`Workflow.finish`, :meth:`Workflow.finish_command`).
"""

from __future__ import annotations

import argparse
import logging
import os
import shlex
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from idcmm.calibration.collect import Insertion
from idcmm.calibration.fileio import FileFormatError
from idcmm.calibration.files import read_calibration
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import Session, SessionWriter, read_session
from idcmm.daemon.bench.guide import (
    Display,
    GuideError,
    HumanOperator,
    Operator,
    OperatorQuit,
    Outcome,
    SpatStep,
    Step,
    check_homed,
    collect,
    connect,
    emulated_arm,
)
from idcmm.daemon.bench.outputs import check_output

log = logging.getLogger(__name__)

#: Emulated arms get this serial unless --emulate-serial names another.
EMULATED_SERIAL = "EMU-PAPER"
#: An articulation whose tip lies this far (mm, nominal model) from its place's first is refused.
MAX_SPAT_SPREAD_MM = 25.0
#: Largest difference of the stylus direction between the two holes of a pair (degrees).
MAX_PAIR_ANGLE_DEG = 5.0

Phase = tuple[Sequence[Step], Callable[[Display], None] | None]


class Workflow:
    """The shared run of a guided bench command; see the module's docstring.

    ``args`` needs ``port``, ``emulate``, ``baud``, ``seed``, ``emulate_serial``,
    ``home``, ``nominal``, ``session``, ``resume``, ``yes``, ``window_s``,
    ``max_spread_deg`` and ``max_distance_error``; an ``operator_hook``
    (callable) may wrap the emulated operator (tests make it err on purpose).
    """

    tool: ClassVar[str] = "idcmmd"
    #: What the collection counts ("insertions", "readings").
    noun: ClassVar[str] = "readings"
    #: Prefixes of the emulated run's temporary folder and of a new session's file name.
    folder_prefix: ClassVar[str] = "idcmm-"
    file_prefix: ClassVar[str] = "session-"

    def __init__(self, args: argparse.Namespace, display: Display) -> None:
        self.args = args
        self.display = display
        self.max_error = float(args.max_distance_error)
        self.writer: SessionWriter | None = None
        self.nominal: KinematicModel | None = None
        self.nominal_source = ""
        self.steps: list[Step] = []
        self.session_path: Path | None = None
        self.workdir = Path.cwd()
        self.collected = False
        self.last_error_mm: float | None = None

    @property
    def session(self) -> Session:
        assert self.writer is not None
        return self.writer.session

    @property
    def arm_flag(self) -> str:
        """How the commands it prints name this run's arm."""
        if self.args.emulate:
            return "--emulate"
        return f"--port {shlex.quote(self.args.port)}" if self.args.port else ""

    # ------------------------------------------------------------ subclass hooks
    def check_args(self) -> None:
        """Refuse inconsistent options and files (:class:`GuideError`) before anything starts;
        subclasses add theirs and call this."""
        session, resume = self.args.session, self.args.resume
        if session and Path(session).exists():
            raise GuideError(f"{session} exists: continue it with --resume {session}")
        if session:
            check_output("--session", session)
        if resume and not Path(resume).is_file():
            raise GuideError(f"--resume {resume}: no such session file")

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
        return [(self.steps, None)]

    def plan_line(self) -> str:
        return f"plan: {len(self.steps)} {self.noun}"

    def prompt(self, step: Step, attempt: int) -> str:
        raise NotImplementedError

    def progress(self, outcome: Outcome) -> str | None:
        return None

    def describe_arm(self, info: Any) -> str:
        return f"arm: {info.product_name} {info.model_name} serial {info.serial} ({info.version})"

    def planning_model(self) -> KinematicModel:
        """The model the plan's joint angles come from: the true arm when emulated (its
        virtual operator needs them), else the nominal (a person needs only the places)."""
        assert self.nominal is not None
        return load_preset("paper-true") if self.args.emulate else self.nominal

    def finish(self) -> int:
        """Solve or evaluate the complete session and report; returns the exit status."""
        raise NotImplementedError

    def finish_command(self) -> str:
        """The command that finishes the job from the complete session alone."""
        raise NotImplementedError

    # ------------------------------------------------------------------- the run
    def execute(self) -> int:
        """:meth:`run` with every expected failure as one line and its exit status.

        Refusals before the collection exit 2 (bad usage or configuration: an
        output path that cannot be written is one), failures after it 1.
        """
        try:
            return self.run()
        except (OperatorQuit, KeyboardInterrupt) as exc:
            where = self.session_path
            if where is None or not where.exists():
                self.display.line(f"{exc or 'interrupted'}; nothing was recorded")
            else:
                again = " ".join(p for p in (self.tool, self.arm_flag, "--resume") if p)
                self.display.line(
                    f"{exc or 'interrupted'}; everything recorded is in {where}: continue with "
                    f"{again} {shlex.quote(str(where))}"
                )
            return 130
        except (GuideError, FileFormatError, ValueError) as exc:
            print(f"{self.tool}: {exc}", file=sys.stderr)
            if self.collected:
                self._finish_hint()
                return 1
            return 2
        except OSError as exc:  # a disk that fills, a folder removed meanwhile
            where = f" ({exc.filename})" if exc.filename else ""
            print(f"{self.tool}: {exc.strerror or exc}{where}", file=sys.stderr)
            if self.collected:
                self._finish_hint()
            return 1

    def _finish_hint(self) -> None:
        print(
            f"{self.tool}: the session {self.session_path} is complete and safe on disk; "
            f"finish with: {self.finish_command()}",
            file=sys.stderr,
        )

    def run(self) -> int:
        """Check, collect (unless the session is only evaluated), finish."""
        self.check_args()
        if self.args.resume:
            self.resume_seed()
        self.session_path, self.workdir = self.paths()
        self.args.session_path = self.session_path  # for a caller's own messages
        self.prepare()
        self.collect()
        self.collected = True
        return self.finish()

    def paths(self) -> tuple[Path, Path]:
        """(session file, working folder for the outputs)."""
        for given in (self.args.resume, self.args.session):
            if given:
                p = Path(given)
                return p, p.parent
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        folder = (
            Path(tempfile.mkdtemp(prefix=self.folder_prefix)) if self.args.emulate else Path.cwd()
        )
        return folder / f"{self.file_prefix}{stamp}.jsonl", folder

    def resume_seed(self) -> None:
        """A resumed session keeps its plan's seed (the emulated operator's too)."""
        try:
            seed = int(read_session(self.args.resume).header.meta["plan"]["seed"])
        except (KeyError, TypeError, ValueError, FileFormatError):
            return  # open_session explains what is wrong with the file
        given = self.args.seed
        if given is not None and given != seed:
            raise GuideError(f"{self.args.resume} was planned with --seed {seed}, not {given}")
        self.args.seed = seed

    def load_nominal(self, info: Any) -> None:
        if self.args.nominal:
            self.nominal = read_calibration(self.args.nominal)
            self.nominal_source = self.args.nominal
        else:
            from idcmm.daemon.service.loop import calibration_from_arm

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
        args = self.args
        assert self.session_path is not None
        t0 = time.monotonic()
        with ExitStack() as stack:
            arm, operator, info = self._arm(stack)
            self.display.line(self.describe_arm(info))
            self.load_nominal(info)
            assert self.nominal is not None
            if args.nominal:
                self.display.line(f"nominal model: {args.nominal} ({self.nominal.digest()})")
            else:
                self.display.line(
                    f"nominal model: the arm's own EEPROM parameters ({self.nominal.digest()})"
                )
            check_homed(arm, self.display, home_now=args.home, homed=getattr(info, "homed", None))
            self.writer = self.open_session(self.session_path, info.identity())
            stack.callback(self.writer.close)
            self.steps = self.make_steps()
            done = sum(1 for s in self.steps if s.done_in(self.session))
            verb = "resuming" if args.resume else "recording"
            self.display.line(
                f"{verb} {self.session_path}: {done} of {len(self.steps)} {self.noun} "
                "already recorded"
            )
            self.display.line(self.plan_line())
            guide = collect(
                arm,
                self.writer,
                self.display,
                operator,
                self.phases(),
                prompt=self.prompt,
                progress=self.progress,
                check=self.check,
                emulated=args.emulate,
                interactive=not args.yes,
                window_s=args.window_s,
                max_spread_deg=args.max_spread_deg,
            )
            assert all(s.done_in(self.session) for s in self.steps)
            self.display.line(guide.summary(len(self.steps), self.noun, time.monotonic() - t0))

    def _arm(self, stack: ExitStack) -> tuple[Any, Operator, Any]:
        arm, operator, info = arm_for(self.args, stack)
        stack.callback(arm.close)
        return arm, operator, info

    # ------------------------------------------------------------ shared checks
    def check(self, step: Step, insertion: Insertion, session: Session) -> str | None:
        """Refuse a reading that cannot belong to its step (wrong hole, wrong seat)."""
        if isinstance(step, SpatStep):
            return self._check_seat(step, insertion, session)
        return self._check_pair(step, insertion, session)

    def _check_seat(self, step: SpatStep, insertion: Insertion, session: Session) -> str | None:
        first = next((r for (p, _), r in sorted(session.spat.items()) if p == step.location), None)
        if first is None:
            return None
        assert self.nominal is not None
        tips, _ = self.nominal.tip_and_axis(np.array([first.joint_deg, insertion.joint_deg]))
        gap = float(np.linalg.norm(tips[0] - tips[1]))
        if gap > MAX_SPAT_SPREAD_MM:
            return (
                f"implausible: the tip is {gap:.1f} mm from where articulation "
                f"{first.articulation + 1} put it — is it in the same seat? Seat it again"
            )
        return None

    def _check_pair(self, step: Step, insertion: Insertion, session: Session) -> str | None:
        partner = step.partner(session)
        if partner is None:
            self.last_error_mm = None
            return None
        assert self.nominal is not None
        (p0, p1), (z0, z1) = self.nominal.tip_and_axis(np.array([partner, insertion.joint_deg]))
        dist = float(np.linalg.norm(p0 - p1))
        angle = float(np.degrees(np.arccos(np.clip(z0 @ z1, -1.0, 1.0))))
        err = dist - session.hole_distance_mm
        other = 1 - step.hole
        if abs(err) > self.max_error:
            return (
                f"implausible: the holes come out {dist:.2f} mm apart under the nominal model, "
                f"the fixture's are {session.hole_distance_mm:.2f} mm — is the stylus in hole "
                f"{step.hole}? Insert again (if hole {other} was the wrong one, undo it)"
            )
        if angle > MAX_PAIR_ANGLE_DEG:
            return (
                f"implausible: the stylus leans {angle:.1f}° differently than in hole "
                f"{other} — hold it along the hole's axis and insert again"
            )
        self.last_error_mm = err
        return None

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


def arm_for(args: argparse.Namespace, stack: ExitStack) -> tuple[Any, Operator, Any]:
    """The open arm, who operates it, and its info, from ``--port`` or ``--emulate``.

    The arm is the caller's to close. ``args`` as :class:`Workflow` needs them.
    """
    if args.emulate:
        path, operator = stack.enter_context(
            emulated_arm(
                load_preset("paper-true"),
                load_preset("paper-nominal"),
                seed=args.seed or 0,
                serial=args.emulate_serial or EMULATED_SERIAL,
            )
        )
        hook = getattr(args, "operator_hook", None)  # tests wrap the operator
        operator = hook(operator) if hook is not None else operator
        url: str = path
    else:
        if not args.port:
            raise GuideError("no arm: pass --port URL (e.g. /dev/microscribe) or --emulate")
        url = args.port
        operator = HumanOperator()
    arm, info = connect(url, baudrate=args.baud)
    return arm, operator, info


def command_line(*parts: str | Path | None) -> str:
    """A shell command from its parts (``None`` left out), quoted where needed."""
    return " ".join(shlex.quote(str(p)) for p in parts if p is not None and str(p) != "")


def emulated_install_path() -> Path:
    """Where ``calibrate --emulate --install`` puts the emulated arm's calibration, and
    where ``verify --emulate`` looks for it: the user's state folder, not a temporary one."""
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "idcmm" / "emulated" / "calibration.json"
