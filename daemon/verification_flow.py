"""The verification run behind ``idcmmd verify``, after ISO 10360-12 / ASME B89.4.22.

The length test (the cuboid's certified length at locations spread over
heights, orientations and out to near the reach limit) and the single-point
articulation test (the stylus tip in a conical seat, the arm swung through
several articulations at several places), evaluated with the nominal and
with the calibrated model from the same readings, side by side, with a
pass/fail against the maximum permissible errors given.

The collection is the guided flow of ``idcmmd calibrate`` (:mod:`.guide`):
every still pedal press is checked and recorded in the session file before
the next prompt, so ``--resume FILE`` continues a killed run exactly where it
stopped. ``--emulate`` runs it against an emulated paper arm (nominal Table 1
in its EEPROM, true Table 2 in its joints) whose virtual operator does what
the prompts say. Without ``--calibration`` an emulated run verifies the
calibration solved, as ``idcmmd calibrate solve`` does, from a simulated
session of the paper's experiment (45 locations on two heights, the wrist
turned over at every other one).

``run_verify`` returns the command's exit status: 0 done (and passed, when
MPEs are given), 1 a test failed its MPE.
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from collections.abc import Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from idcmm.calibration.collect import Insertion
from idcmm.calibration.files import FileFormatError, parse_calibration
from idcmm.calibration.model import KinematicModel, load_preset
from idcmm.calibration.session import Session, SessionWriter, read_session
from idcmm.calibration.simulate import PAPER_BOUNDS_MM, PAPER_HOLE_DISTANCE_MM, Placement
from idcmm.calibration.verify import (
    SpatPlace,
    Verification,
    VerificationPlan,
    describe_length_location,
    format_report,
    plan_verification,
    verify_session,
)

from .calibration_flow import arm_for
from .guide import (
    Display,
    EmulatedOperator,
    GuideError,
    Outcome,
    Step,
    check_homed,
    describe_step,
    next_step,
)
from .guide import collect as run_guided

log = logging.getLogger(__name__)

TOOL = "idcmmd verify"
#: An articulation whose tip lies this far (mm, nominal model) from its place's first is refused.
MAX_SPAT_SPREAD_MM = 25.0
TESTS = {"length": ("length",), "spat": ("spat",), "all": ("length", "spat")}


def _check_counts(args: argparse.Namespace) -> None:
    for flag, value, least in (
        ("--locations", args.locations, 1),
        ("--places", args.places, 1),
        ("--articulations", args.articulations, 2),
    ):
        if value < least:
            raise GuideError(f"{flag}: at least {least}, got {value}")


# ------------------------------------------------------------------ steps, records
@dataclass(frozen=True)
class SpatStep(Step):
    """One articulation of the SPAT: ``location`` is the place, ``hole`` the articulation."""

    spat: SpatPlace | None = None

    def done_in(self, session: Session) -> bool:
        return (self.location, self.hole) in session.spat

    def partner(self, session: Session) -> tuple[float, ...] | None:
        return None

    def describe(self) -> str:
        """How the guide names this step (undo messages, retries)."""
        return f"articulation test place {self.location}, articulation {self.hole}"

    @property
    def gamma_deg(self) -> np.ndarray:
        assert self.spat is not None
        return np.array(self.spat.articulations[self.hole].gamma_deg)


def _seat(place: SpatPlace, k: int) -> Placement:
    """The conical seat as a one-point 'placement' (what a Step carries)."""
    a = place.articulations[k]
    holes = np.array([place.point_mm, place.point_mm])
    axis = np.array(a.axis)
    holes.setflags(write=False)
    axis.setflags(write=False)
    return Placement(holes, axis, 0.0, place.point_mm[2], a.wrist_flipped)


def make_steps(plan: VerificationPlan, tests: Sequence[str]) -> list[Step]:
    """Length locations (hole 0, hole 1) first, then every articulation of every place."""
    steps: list[Step] = []
    if "length" in tests:
        for j, placement in enumerate(plan.length):
            for hole in (0, 1):
                steps.append(Step(len(steps), "insertion", j, hole, placement))
    if "spat" in tests:
        for p, place in enumerate(plan.spat):
            for k in range(len(place.articulations)):
                steps.append(
                    SpatStep(len(steps), "spat", p, k, _seat(place, k), spat=place)  # type: ignore[arg-type]
                )
    return steps


class VerifyWriter:
    """The session writer as the guide sees it: SPAT steps become ``spat`` records."""

    def __init__(self, writer: SessionWriter) -> None:
        self.inner = writer

    @property
    def session(self) -> Session:
        return self.inner.session

    def insertion(self, *, kind: str, location: int, hole: int, **fields: Any) -> Any:
        if kind == "spat":
            fields.pop("validation", None)
            return self.inner.spat(place=location, articulation=hole, **fields)
        return self.inner.insertion(kind=kind, location=location, hole=hole, **fields)  # type: ignore[arg-type]

    def undo(self, *, kind: str, location: int, hole: int) -> None:
        if kind == "spat":
            self.inner.undo_spat(place=location, articulation=hole)
        else:
            self.inner.undo(kind=kind, location=location, hole=hole)  # type: ignore[arg-type]

    def close(self) -> None:
        self.inner.close()


class VerifyOperator:
    """The emulated operator, who also swings the arm into each planned articulation.

    The seating error of step ``i`` comes from ``(seed, i, attempt)``, as for
    the calibration's steps, so a resumed run repeats the same readings.
    """

    def __init__(self, base: EmulatedOperator) -> None:
        self.base = base

    def perform(self, step: Step, attempt: int) -> None:
        if isinstance(step, SpatStep):
            rng = np.random.default_rng((self.base.seed, step.index, attempt))
            gamma = step.gamma_deg
            self.base.go_to(gamma + rng.normal(0.0, self.base.seating_deg, gamma.shape))
        else:
            self.base.perform(step, attempt)

    def go_home(self) -> None:
        self.base.go_home()


# ------------------------------------------------------------------ the prompts
class VerifyFlow:
    """Prompts, plausibility checks and the progress line of one verification run."""

    def __init__(
        self,
        plan: VerificationPlan,
        steps: list[Step],
        writer: SessionWriter,
        nominal: KinematicModel,
        max_error: float,
    ) -> None:
        self.plan = plan
        self.writer = writer
        self.steps = steps
        self.nominal = nominal
        self.max_error = max_error
        self.n_length = sum(1 for s in steps if s.kind == "insertion") // 2
        self.n_spat = sum(1 for s in steps if s.kind == "spat")

    def prompt(self, step: Step, attempt: int) -> str:
        again = " (again)" if attempt else ""
        undo = "   [other pedal or 'u': undo]"
        if isinstance(step, SpatStep):
            assert step.spat is not None
            head = f"Articulation test, place {step.location + 1} of {len(self.plan.spat)}"
            where = ""
            if step.hole == 0:
                where = f" — put the conical seat {step.spat.describe(plate_mm=self.plan.plate_mm)}"
            what = step.spat.articulations[step.hole].describe()
            return (
                f"{head}{where}\n  articulation {step.hole + 1} of {len(step.spat.articulations)}: "
                f"tip in the seat, {what}; press the pedal{again}{undo}"
            )
        where = ""
        if step.hole == 0:
            where = f" — place the cuboid {describe_length_location(self.plan, step.location)}"
        return (
            f"Length test, location {step.location + 1} of {len(self.plan.length)}{where}\n"
            f"  insert in hole {step.hole}, press the pedal{again}{undo}"
        )

    def check(self, step: Step, insertion: Insertion, session: Session) -> str | None:
        """Refuse a reading that cannot belong to the step (wrong hole, wrong seat)."""
        if isinstance(step, SpatStep):
            first = next(
                (r for (p, _), r in sorted(session.spat.items()) if p == step.location), None
            )
            if first is None:
                return None
            tips, _ = self.nominal.tip_and_axis(np.array([first.joint_deg, insertion.joint_deg]))
            gap = float(np.linalg.norm(tips[0] - tips[1]))
            if gap > MAX_SPAT_SPREAD_MM:
                return (
                    f"implausible: the tip is {gap:.1f} mm from where articulation "
                    f"{first.articulation + 1} put it — is it in the same seat? Seat it again"
                )
            return None
        partner = step.partner(session)
        if partner is None:
            return None
        tips, _ = self.nominal.tip_and_axis(np.array([partner, insertion.joint_deg]))
        dist = float(np.linalg.norm(tips[0] - tips[1]))
        if abs(dist - session.hole_distance_mm) > self.max_error:
            return (
                f"implausible: the holes come out {dist:.2f} mm apart under the nominal model, "
                f"the cuboid's are {session.hole_distance_mm:.2f} mm — is the stylus in hole "
                f"{step.hole}? Insert again"
            )
        return None

    def progress(self, outcome: Outcome) -> str | None:
        if outcome.kind not in ("recorded", "undone"):
            return None
        session = self.writer.session
        return (
            f"length {len(session.complete_locations())}/{self.n_length} locations · "
            f"articulations {len(session.spat)}/{self.n_spat}"
        )


# ------------------------------------------------------------------ calibration
def load_model(spec: str) -> KinematicModel:
    """A model from a calibration file or ``preset:NAME``."""
    if spec.startswith("preset:"):
        try:
            return load_preset(spec.removeprefix("preset:"))
        except ValueError as exc:
            raise GuideError(f"--calibration: {exc}") from None
    return KinematicModel.load(spec)


def simulated_calibration(seed: int, workdir: Path) -> KinematicModel:
    """The paper's experiment simulated and solved as ``idcmmd calibrate solve`` does.

    45 training and 15 validation locations on the plate and the 80 mm block,
    the wrist turned over at every other one; written to ``workdir``.
    """
    from idcmm.calibration.simulate import simulate_preset
    from idcmm.calibration.solve import calibrate_session

    folder = workdir / "simulated-calibration"
    paths = simulate_preset(
        folder, seed=seed, heights_mm=(30.0, 80.0), wrist_flip="alternate", overwrite=True
    )
    cal = calibrate_session(
        read_session(paths["train"]),
        KinematicModel.load(paths["nominal"]),
        method="spsa+lm",
        seed=0,
        validate=read_session(paths["validate"]),
    )
    out = folder / "calibration.json"
    cal.model.save(out)
    log.info("simulated calibration written to %s", out)
    return cal.model


# --------------------------------------------------------------------- sessions
def open_session(
    args: argparse.Namespace,
    path: Path,
    identity: dict[str, str],
    planning_model: KinematicModel,
    tests: Sequence[str],
    nominal: tuple[KinematicModel, str],
) -> tuple[SessionWriter, VerificationPlan, tuple[str, ...]]:
    """Create the session with its plan, or reopen ``--resume`` after checking it."""
    if args.resume:
        writer = SessionWriter.resume(path)
        try:
            meta = writer.session.header.meta
            if meta.get("tool") != TOOL:
                raise ValueError("no verification plan in its header")
            plan = VerificationPlan.from_json(meta["plan"])
            recorded_tests = tuple(str(t) for t in meta["tests"])
        except (KeyError, TypeError, ValueError) as exc:
            writer.close()
            raise GuideError(f"{path}: not a session of {TOOL} ({exc})") from None
        had = writer.session.header.arm.get("serial")
        if had is not None and had != identity.get("serial"):
            writer.close()
            raise GuideError(
                f"{path} belongs to the arm with serial {had}; the connected arm is serial "
                f"{identity.get('serial')}: start a new verification for this arm"
            )
        for w in writer.session.warnings:
            log.warning("%s", w)
        return writer, plan, recorded_tests
    d = args.hole_distance or PAPER_HOLE_DISTANCE_MM
    plan = plan_verification(
        planning_model,
        seed=args.seed or 0,
        locations=args.locations if "length" in tests else 0,
        places=args.places if "spat" in tests else 0,
        articulations=args.articulations,
        hole_distance_mm=d,
    )
    bounds = (
        PAPER_BOUNDS_MM if PAPER_BOUNDS_MM[0] <= d <= PAPER_BOUNDS_MM[1] else (d - 0.25, d + 0.25)
    )
    meta = {
        "tool": TOOL,
        "tests": list(tests),
        "emulated": bool(args.emulate),
        "nominal": nominal[0].to_document(),
        "nominal_source": nominal[1],
        "plan": plan.to_json(),
    }
    try:
        writer = SessionWriter.create(
            path, hole_distance_mm=d, bounds_mm=bounds, arm=identity, meta=meta
        )
    except FileExistsError:
        raise GuideError(f"{path} exists: continue it with --resume {path}") from None
    return writer, plan, tuple(tests)


def _resume_seed(args: argparse.Namespace) -> None:
    try:
        seed = int(read_session(args.resume).header.meta["plan"]["seed"])
    except (KeyError, TypeError, ValueError, FileFormatError):
        return  # open_session explains what is wrong with the file
    if args.seed is not None and args.seed != seed:
        raise GuideError(f"{args.resume} was planned with --seed {seed}, not {args.seed}")
    args.seed = seed


def _paths(args: argparse.Namespace) -> tuple[Path, Path]:
    """(session file, working folder)."""
    for given in (args.resume, args.session):
        if given:
            p = Path(given)
            return p, p.parent
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    folder = Path(tempfile.mkdtemp(prefix="idcmm-verify-")) if args.emulate else Path.cwd()
    return folder / f"verify-{stamp}.jsonl", folder


# ---------------------------------------------------------------------- the run
def collect(
    args: argparse.Namespace, display: Display, session_path: Path
) -> tuple[KinematicModel, tuple[str, ...], str]:
    """Connect, plan, and record every step; returns (nominal, tests, nominal source)."""
    # The calibration flow's arm setup; its operator hook lets verify's operator
    # also swing the arm through the articulations.
    with ExitStack() as stack, arm_for(args, stack) as (arm, operator, info):
        identity = info.identity()
        display.line(
            f"arm: {info.product_name} {info.model_name} serial {info.serial} ({info.version})"
        )
        if args.nominal:
            nominal = KinematicModel.load(args.nominal)
            source = args.nominal
        else:
            from .service import calibration_from_arm

            nominal = calibration_from_arm(info).model
            source = "the arm's EEPROM parameters"
        check_homed(arm, display, home_now=args.home, homed=getattr(info, "homed", None))
        planning = load_preset("paper-true") if args.emulate else nominal
        writer, plan, tests = open_session(
            args, session_path, identity, planning, TESTS[args.test], (nominal, source)
        )
        stack.callback(writer.close)
        steps = make_steps(plan, tests)
        flow = VerifyFlow(plan, steps, writer, nominal, args.max_distance_error)
        done = sum(1 for s in steps if s.done_in(writer.session))
        verb = "resuming" if args.resume else "recording"
        display.line(f"{verb} {session_path}: {done} of {len(steps)} readings already recorded")
        display.line(
            f"plan: {len(plan.length)} length locations on heights {list(plan.heights_mm)} mm "
            f"out to near the reach limit, {len(plan.spat)} articulation places × "
            f"{len(plan.spat[0].articulations) if plan.spat else 0} articulations"
        )
        t0 = time.monotonic()
        guide = run_guided(
            arm,
            VerifyWriter(writer),  # type: ignore[arg-type]
            display,
            operator,
            [(steps, None)],
            prompt=flow.prompt,
            progress=flow.progress,
            check=flow.check,
            emulated=args.emulate,
            interactive=not args.yes,
            window_s=args.window_s,
            max_spread_deg=args.max_spread_deg,
        )
        assert next_step(steps, writer.session) is None
        display.line(guide.summary(len(steps), "readings", time.monotonic() - t0))
    return nominal, tests, source


def _calibrated(
    args: argparse.Namespace, display: Display, workdir: Path, *, emulated: bool
) -> tuple[KinematicModel, str]:
    """The model under verification and where it came from."""
    if args.calibration is None and not emulated:
        raise GuideError("--calibration CAL: name the calibration file to verify")
    spec = args.calibration or "simulated"
    if spec != "simulated":
        return load_model(spec), spec
    if not emulated:
        raise GuideError("--calibration simulated only makes sense for an emulated arm")
    display.line("calibration: solving a simulated session of the paper's experiment ...")
    model = simulated_calibration(args.seed or 0, workdir)
    return model, "solved from a simulated paper session (idcmmd calibrate solve)"


def recorded(args: argparse.Namespace) -> tuple[Session, KinematicModel, tuple[str, ...], str]:
    """A complete session evaluated without an arm: (session, nominal, tests, nominal source)."""
    session = read_session(args.resume)
    meta = session.header.meta
    try:
        if meta.get("tool") != TOOL:
            raise ValueError("no verification plan in its header")
        plan = VerificationPlan.from_json(meta["plan"])
        tests = tuple(str(t) for t in meta["tests"])
    except (KeyError, TypeError, ValueError) as exc:
        raise GuideError(f"{args.resume}: not a session of {TOOL} ({exc})") from None
    todo = next_step(make_steps(plan, tests), session)
    if todo is not None:
        raise GuideError(
            f"{args.resume} is not complete ({describe_step(todo)} is next): "
            "continue it with --port URL or --emulate"
        )
    if args.nominal:
        return session, KinematicModel.load(args.nominal), tests, args.nominal
    if "nominal" not in meta:
        raise GuideError(f"{args.resume}: no nominal model in its header; pass --nominal CAL")
    nominal = parse_calibration(
        json.dumps(meta["nominal"]), source=f"{args.resume}: header meta.nominal"
    )
    return session, nominal, tests, str(meta.get("nominal_source", "the session header"))


def run_verify(args: argparse.Namespace, display: Display, out: Any) -> int:
    _check_counts(args)
    if args.resume:
        _resume_seed(args)
    session_path, workdir = _paths(args)
    if args.port or args.emulate:
        calibrated, cal_source = _calibrated(args, display, workdir, emulated=args.emulate)
        nominal, tests, nom_source = collect(args, display, session_path)
        session = read_session(session_path)
    else:
        session, nominal, tests, nom_source = recorded(args)
        emulated = bool(session.header.meta.get("emulated"))
        calibrated, cal_source = _calibrated(args, display, workdir, emulated=emulated)
    verification = verify_session(
        session,
        {"nominal": nominal, "calibrated": calibrated},
        tests=tests,
        mpe_length_mm=args.mpe_length,
        mpe_spat_mm=args.mpe_spat,
        sources={"nominal": nom_source, "calibrated": cal_source},
    )
    if args.json:
        out.write(json.dumps(verification.to_json(), indent=2) + "\n")
    else:
        out.write(format_report(verification) + "\n")
    out.flush()
    if args.plot:
        plot_verification(verification, args.plot)
        display.line(f"plot written to {args.plot}")
    return 1 if verification.passed is False else 0


def plot_verification(v: Verification, path: str | Path) -> None:
    """Per-location errors of every model, length test above, SPAT below (matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # the [plot] extra
        raise GuideError(f"--plot needs matplotlib (pip install idcmm[plot]): {exc}") from None
    names = list(v.models)
    panels = [t for t in ("length", "spat") if getattr(v, t)]
    fig, axes = plt.subplots(len(panels), 1, figsize=(10, 3.6 * len(panels)), squeeze=False)
    width = 0.8 / len(names)
    for ax, test in zip(axes[:, 0], panels, strict=True):
        if test == "length":
            first = v.length[names[0]]
            x = np.arange(first.n)
            for i, n in enumerate(names):
                ax.bar(x + i * width, v.length[n].errors_mm, width, label=n)
            if first.mpe_mm is not None:
                for s in (1, -1):
                    ax.axhline(s * first.mpe_mm, color="k", ls="--", lw=0.8)
            ax.set_xticks(x + width * (len(names) - 1) / 2, [str(loc) for loc in first.locations])
            ax.set_xlabel("length-test location")
            ax.set_ylabel("E = measured − certified (mm)")
            ax.axhline(0.0, color="k", lw=0.5)
            ax.set_title(f"Length test, certified {first.certified_mm:.3f} mm")
        else:
            first_s = v.spat[names[0]]
            labels = [f"{p.place}.{a}" for p in first_s.places for a in p.articulations]
            x = np.arange(len(labels))
            for i, n in enumerate(names):
                dev = np.concatenate([p.deviations_mm for p in v.spat[n].places])
                ax.bar(x + i * width, dev, width, label=n)
            if first_s.mpe_mm is not None:
                ax.axhline(first_s.mpe_mm, color="k", ls="--", lw=0.8)
            ax.set_xticks(x + width * (len(names) - 1) / 2, labels, rotation=90, fontsize=7)
            ax.set_xlabel("place.articulation")
            ax.set_ylabel("δ from the place's mean (mm)")
            ax.set_yscale("log")
            ax.set_title("Single-point articulation test")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
