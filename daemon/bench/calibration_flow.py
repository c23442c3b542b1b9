"""The guided calibration behind ``idcmmd calibrate``, from the arm to the daemon.

The bench workflow (:class:`~idcmm.daemon.bench.workflow.Workflow`) with these steps:

1. repeatability: one placement measured ``--repeats`` times, returning to
   the home rest in between, so the solver knows the noise;
2. training and validation locations, in the order of the plan
   (:func:`idcmm.calibration.planning.design.make_plan`): where the cuboid goes, which
   wrist posture, hole 0, hole 1 — each checked against the nominal model;
3. the cone seat (unless ``--no-articulation``): places on both heights
   chosen for identifiability (:func:`idcmm.calibration.planning.design.plan_cone_seats`),
   the stylus swung through articulations at each (tilted in several
   directions, both wrist postures), recorded as the session's ``spat``
   records — the only step that tilts the stylus, so the only one that sees
   the tip offset along it (``hz``);
4. solve with the default method, as ``idcmmd calibrate solve`` does, print
   the report, write the calibration; ``--install`` puts it where the daemon
   reads it.

``--emulate`` runs the same flow against an emulated arm (nominal Table 1 in
its EEPROM, true Table 2 in its joints) whose virtual operator does what the
prompts say.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from idcmm.calibration.fileio import atomic_write_text
from idcmm.calibration.files import write_calibration
from idcmm.calibration.fixture import SpatPlace, describe_placement
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.planning.articulations import (
    CONE_SEAT_ARTICULATIONS,
    CONE_SEAT_PLACES,
    plan_cone_seats,
)
from idcmm.calibration.planning.design import Plan, condition_number, location_jacobians, make_plan
from idcmm.calibration.session import Session, SessionWriter
from idcmm.daemon.bench.guide import Display, GuideError, Outcome, SpatStep, Step, spat_steps
from idcmm.daemon.bench.outputs import check_output
from idcmm.daemon.bench.workflow import (
    EMULATED_SERIAL,
    Phase,
    Workflow,
    command_line,
    emulated_install_path,
)

log = logging.getLogger(__name__)

TOOL = "idcmmd calibrate"
DEFAULT_HOLE_DISTANCE_MM = 40.05
DEFAULT_BOUNDS_MM = (39.80, 40.20)
#: Cone-seat places kept out of the solve by default, for the held-out articulation spread.
CONE_SEAT_HELD_OUT = 2
#: What a calibration without the cone seat cannot see (said in its report).
UNSEEN_WITHOUT_ARTICULATION = (
    "no cone-seat articulations (--no-articulation): the stylus never tilted, so the tip "
    "offset along the stylus (hz) stays at its nominal value and how the tip offset trades "
    "against the wrist offsets is not observed; points taken with a tilted stylus keep "
    "those errors (idcmmd verify's articulation test shows them)"
)

__all__ = [
    "EMULATED_SERIAL",
    "CalibrationFlow",
    "install",
    "install_target",
    "put_in_place",
    "run_flow",
]


# ----------------------------------------------------------------------- options
def _bounds(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise GuideError(
            f"--bounds: expected LO,HI in mm (e.g. 39.80,40.20), got {text!r}"
        ) from None
    if not lo < hi:
        raise GuideError(f"--bounds: LO must be below HI, got {text!r}")
    return lo, hi


def _heights(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise GuideError(f"--heights: expected mm values like 30,80, got {text!r}") from None
    if not values:
        raise GuideError("--heights: name at least one plate height")
    return values


def _locations(text: str | None) -> list[int]:
    if not text:
        return []
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise GuideError(
            f"--remeasure: expected location numbers like 17,23, got {text!r}"
        ) from None


def _check_counts(args: argparse.Namespace) -> None:
    if args.locations < 2:
        raise GuideError(f"--locations: at least 2 are needed to solve, got {args.locations}")
    if args.validation < 0 or args.repeats < 0:
        raise GuideError("--validation and --repeats must not be negative")
    if args.remeasure and not args.resume:
        raise GuideError("--remeasure needs --resume SESSION")
    if args.install and args.no_solve:
        raise GuideError("--install needs a solved calibration; drop --no-solve")


# ---------------------------------------------------------------------- sessions
def _steps(
    plan: Plan, repeats: int, cone_seats: tuple[SpatPlace, ...], held_out: Sequence[int] = ()
) -> list[Step]:
    """Repeats (one placement, home rest in between), every planned location, the cone seat."""
    steps: list[Step] = []
    fixed = plan.training[0].placement
    for r in range(repeats):
        for hole in (0, 1):
            steps.append(Step(len(steps), "repeat", r, hole, fixed, False, hole == 0))
    for loc in plan.locations:
        for hole in (0, 1):
            steps.append(
                Step(len(steps), "insertion", loc.location, hole, loc.placement, loc.validation)
            )
    steps.extend(spat_steps(cone_seats, start=len(steps), held_out=held_out))
    return steps


def _in_plan(plan: Plan, location: int) -> bool:
    return any(p.location == location for p in plan.locations)


def _cond(c: float) -> str:
    return "∞ (more locations needed)" if not np.isfinite(c) else f"{c:.3g}"


class CalibrationFlow(Workflow):
    """``idcmmd calibrate``'s guided run: repeats, hole pairs, cone seat, solve, install."""

    tool = TOOL
    noun = "insertions"
    folder_prefix = "idcmm-calibrate-"
    file_prefix = "session-"

    def __init__(self, args: argparse.Namespace, display: Display) -> None:
        super().__init__(args, display)
        self.plan: Plan | None = None
        self.repeats = 0
        self.cone_seats: tuple[SpatPlace, ...] = ()
        #: Cone-seat places kept out of the solve, to check its articulation spread.
        self.held_out_places: list[int] = []
        self.out: Path | None = None
        self.nominal_path: Path | None = None

    @property
    def plate_mm(self) -> float:
        assert self.plan is not None
        return self.plan.heights_mm[0]

    # ----------------------------------------------------------------- checks
    def check_args(self) -> None:
        args = self.args
        _check_counts(args)
        if (
            getattr(args, "cone_places", CONE_SEAT_PLACES) < 1
            or getattr(args, "articulations", CONE_SEAT_ARTICULATIONS) < 2
        ):
            raise GuideError("--cone-places: at least 1; --articulations: at least 2")
        if getattr(args, "cone_held_out", CONE_SEAT_HELD_OUT) < 0:
            raise GuideError("--cone-held-out must not be negative")
        super().check_args()

    def prepare(self) -> None:
        assert self.session_path is not None
        args = self.args
        if args.no_solve:
            return
        self.out = Path(args.out) if args.out else self.default_out()
        check_output("--out", self.out)
        if args.install:
            _check_installable(install_target(args, self.workdir))

    def default_out(self) -> Path:
        assert self.session_path is not None
        return self.workdir / (self.session_path.stem + "-calibration.json")

    # ---------------------------------------------------------------- session
    def open_session(self, path: Path, identity: dict[str, str]) -> SessionWriter:
        writer, self.plan, self.repeats, self.cone_seats = open_session(
            self.args, path, identity, self.nominal, self.planning_model(), self
        )
        self.held_out_places = [
            int(p) for p in writer.session.header.meta.get("held_out_places", ())
        ]
        self._keep_nominal(path)
        return writer

    def _keep_nominal(self, session_path: Path) -> None:
        """The nominal model as a file beside the session (what ``calibrate solve`` needs)."""
        if self.args.nominal:
            self.nominal_path = Path(self.args.nominal)
            return
        assert self.nominal is not None
        self.nominal_path = session_path.with_name(session_path.stem + "-nominal.json")
        write_calibration(self.nominal, self.nominal_path)

    def make_steps(self) -> list[Step]:
        assert self.plan is not None
        return _steps(self.plan, self.repeats, self.cone_seats, self.held_out_places)

    def phases(self) -> list[Phase]:
        repeat_steps = [s for s in self.steps if s.kind == "repeat"]
        return [(repeat_steps, self.repeatability_line), (self.steps, None)]

    def describe_arm(self, info: Any) -> str:
        return (
            f"arm: {info.product_name} {info.model_name} serial {info.serial} ({info.version}), "
            f"counts/rev {list(info.counts_per_rev)}"
        )

    def plan_line(self) -> str:
        plan = self.plan
        assert plan is not None
        heights = plan.heights_mm
        text = (
            f"plan: {len(plan.training)} training + {len(plan.validation)} validation locations "
            f"on {len(heights)} height(s) {list(heights)} mm, wrist alternately turned over; "
            f"predicted condition number {_cond(plan.predicted_condition[-1])} over "
            f"{len(plan.identifiable)} identifiable parameters"
        )
        if self.cone_seats:
            n = len(self.cone_seats[0].articulations)
            held = len(self.held_out_places)
            text += (
                f"; then the cone seat at {len(self.cone_seats) - held} places + {held} held out"
                f" × {n} articulations (stylus tilted, both wrist postures)"
            )
        else:
            text += "; no cone seat (--no-articulation)"
        return text

    # ---------------------------------------------------------------- prompts
    def prompt(self, step: Step, attempt: int) -> str:
        if isinstance(step, SpatStep):
            return self.spat_prompt(
                step, attempt, places=len(self.cone_seats), plate_mm=self.plate_mm
            )
        assert self.plan is not None
        again = " (again)" if attempt else ""
        if step.kind == "repeat":
            head = f"Repeatability {step.location + 1}/{self.count('repeat')}: " + (
                "return the arm to its home rest, then " if step.from_home else ""
            )
            if step.location == 0 and step.hole == 0:
                head += (
                    "place the cuboid "
                    f"{describe_placement(step.placement, plate_mm=self.plate_mm)}; "
                )
            return f"{head}insert in hole {step.hole}, press the pedal{again}"
        k = self.plan.locations.index(self.plan.by_location(step.location))
        n_train = len(self.plan.training)
        if step.validation:
            head = f"Validation location {k - n_train + 1} of {len(self.plan.validation)}"
        else:
            head = f"Location {k + 1} of {n_train}"
        where = ""
        if step.hole == 0:
            where = (
                f" — place the cuboid {describe_placement(step.placement, plate_mm=self.plate_mm)}"
            )
        return (
            f"{head} (#{step.location}){where}\n  insert in hole {step.hole}, press the pedal"
            f"{again}   [other pedal or 'u': undo]"
        )

    def count(self, kind: str) -> int:
        return sum(1 for s in self.steps if s.kind == kind and s.hole == 0)

    def progress(self, outcome: Outcome) -> str | None:
        session = self.session
        if outcome.kind in ("refused", "rejected", "nothing-to-undo") or outcome.step is None:
            return None  # the reason is on the line above; nothing changed
        if isinstance(outcome.step, SpatStep):
            total = sum(len(p.articulations) for p in self.cone_seats)
            places = len({p for p, _ in session.spat})
            return f"cone seat: {len(session.spat)}/{total} articulations at {places} place(s)"
        if outcome.kind == "recorded" and outcome.step.partner(session) is None:
            return None  # the first hole of a pair changes nothing worth a line
        if outcome.step.kind == "repeat":
            done = len(session.repeat_pairs()[1])
            text = f"repeatability: {done}/{self.count('repeat')} pairs"
            if self.last_error_mm is not None:
                text += f" · last hole distance {self.last_error_mm:+.3f} mm off D (nominal)"
            return text
        plan = self.plan
        assert plan is not None and self.nominal is not None
        train = session.complete_locations(validation=False)
        valid = session.complete_locations(validation=True)
        placed = [plan.by_location(loc).placement for loc in train if _in_plan(plan, loc)]
        spacer = sum(1 for p in placed if abs(p.height_mm - self.plate_mm) > 1e-6)
        flipped = sum(1 for p in placed if p.wrist_flipped)
        q0, q1, _ = session.pairs(train)
        cond = condition_number(location_jacobians(self.nominal, q0, q1), plan.identifiable)
        text = (
            f"locations {len(train)}/{len(plan.training)} + validation "
            f"{len(valid)}/{len(plan.validation)}"
            f" · plate {len(placed) - spacer}, spacer {spacer}, wrist over {flipped}"
            f" · condition {_cond(cond)} over {len(plan.identifiable)} parameters"
        )
        if self.last_error_mm is not None and outcome.kind == "recorded":
            text += f" · last pair {self.last_error_mm:+.3f} mm off D (nominal)"
        return text

    def repeatability_line(self, display: Display) -> None:
        if self.count("repeat"):
            display.line(self.repeatability())

    def repeatability(self) -> str:
        assert self.nominal is not None
        r0, r1 = self.session.repeat_pairs()
        n = min(len(r0), len(r1))
        if n < 2:
            return "repeatability: fewer than 2 repeated pairs (the solver uses default noise)"
        p0, _ = self.nominal.tip_and_axis(r0[:n])
        p1, _ = self.nominal.tip_and_axis(r1[:n])
        d = np.linalg.norm(p0 - p1, axis=1)
        return (
            f"repeatability: hole distance {d.mean():.4f} mm, standard deviation "
            f"{d.std(ddof=1):.4f} mm over {n} pairs (sets SPSA's C and the noise weights)"
        )

    # ----------------------------------------------------------------- finish
    def finish(self) -> int:
        args = self.args
        assert self.session_path is not None and self.nominal is not None
        if args.no_solve:
            self.display.line(
                f"session complete: solve it with `{self.finish_command(with_out=False)}`"
            )
            return 0
        assert self.out is not None
        cal = solve_and_report(
            self.session_path,
            self.nominal,
            self.out,
            self.display,
            as_json=args.json,
            arm_flag=self.arm_flag,
        )
        if not self.session.spat:
            self.display.line(UNSEEN_WITHOUT_ARTICULATION)
        status = 0
        if args.install:
            target = install_target(args, self.workdir)
            if not install(cal, target, self.display, reload_pid=args.reload_pid):
                status = 1
        return status

    def finish_command(self, *, with_out: bool = True) -> str:
        out = self.out or self.default_out()
        return command_line(
            "idcmmd", "calibrate", "solve", self.session_path,
            "--nominal", self.nominal_path or "NOMINAL.json",
            *(("--out", out) if with_out else ("--out", "CAL.json")),
        )  # fmt: skip


def open_session(
    args: argparse.Namespace,
    path: Path,
    arm_identity: dict[str, str],
    nominal: KinematicModel | None,
    planning: KinematicModel,
    flow: Workflow,
) -> tuple[SessionWriter, Plan, int, tuple[SpatPlace, ...]]:
    """Create the session file, or reopen ``--resume`` after checking it is this arm's."""
    assert nominal is not None
    d = args.hole_distance
    bounds = _bounds(args.bounds)
    if args.resume:
        writer = SessionWriter.resume(path)
        flow.refuse_other_arm(writer, arm_identity)
        try:
            _check_fixture(writer.session, d, bounds, args.fixture)
            meta = writer.session.header.meta
            plan = Plan.from_json(meta["plan"])
            repeats = int(meta["repeats"])
            seats = tuple(SpatPlace.from_json(p) for p in meta.get("cone_seats", ()))
        except (GuideError, KeyError, TypeError, ValueError) as exc:
            writer.close()
            if isinstance(exc, GuideError):
                raise
            raise GuideError(f"{path}: not a session of {TOOL} ({exc})") from None
        if meta.get("nominal_digest") != nominal.digest():
            log.warning(
                "%s: the session was started with nominal model %s, this run has %s",
                path,
                meta.get("nominal_digest"),
                nominal.digest(),
            )
        for loc in _locations(args.remeasure):
            if not _in_plan(plan, loc):
                writer.close()
                raise GuideError(f"--remeasure: location {loc} is not in this session's plan")
            for hole in (0, 1):
                if (loc, hole) in writer.session.insertions:
                    writer.undo(kind="insertion", location=loc, hole=hole)
        return writer, plan, repeats, seats
    hole_distance = d if d is not None else DEFAULT_HOLE_DISTANCE_MM
    lo, hi = bounds or DEFAULT_BOUNDS_MM
    if not (hole_distance > 0 and lo <= hole_distance <= hi):
        raise GuideError(
            f"--hole-distance/--bounds: D = {hole_distance} mm must be positive and lie "
            f"within the bounds [{lo}, {hi}] mm"
        )
    heights = _heights(args.heights)
    plan = make_plan(
        nominal,
        locations=args.locations,
        validation=args.validation,
        seed=args.seed or 0,
        heights_mm=heights,
        hole_distance_mm=hole_distance,
    )
    seats: tuple[SpatPlace, ...] = ()
    train_places = getattr(args, "cone_places", CONE_SEAT_PLACES)
    held = getattr(args, "cone_held_out", CONE_SEAT_HELD_OUT)
    if not getattr(args, "no_articulation", False):
        seats = plan_cone_seats(  # the planner's last places, the least informative, held out
            planning,
            places=train_places + held,
            articulations=getattr(args, "articulations", CONE_SEAT_ARTICULATIONS),
            seed=args.seed or 0,
            heights_mm=heights,
        )
    try:
        writer = SessionWriter.create(
            path,
            hole_distance_mm=hole_distance,
            bounds_mm=bounds or DEFAULT_BOUNDS_MM,
            arm=arm_identity,
            meta=_meta(args, plan, nominal, seats, list(range(train_places, len(seats)))),
        )
    except FileExistsError:
        raise GuideError(f"{path} exists: continue it with --resume {path}") from None
    return writer, plan, args.repeats, seats


def _meta(
    args: argparse.Namespace,
    plan: Plan,
    nominal: KinematicModel,
    seats: tuple[SpatPlace, ...],
    held_out_places: list[int],
) -> dict[str, Any]:
    return {
        "tool": TOOL,
        "fixture_name": args.fixture,
        "repeats": args.repeats,
        "locations": args.locations,
        "validation": args.validation,
        "emulated": bool(args.emulate),
        "nominal_digest": nominal.digest(),
        "plan": plan.to_json(),
        "articulation": bool(seats),
        "cone_seats": [p.to_json() for p in seats],
        "held_out_places": held_out_places,
    }


def _check_fixture(
    session: Session,
    hole_distance: float | None,
    bounds: tuple[float, float] | None,
    fixture: str | None,
) -> None:
    """Refuse to continue another fixture's session."""
    head = session.header
    fx = head.fixture
    if hole_distance is not None and abs(hole_distance - fx.hole_distance_mm) > 1e-9:
        raise GuideError(
            f"{session.path} was taken with a fixture of D = {fx.hole_distance_mm} mm, "
            f"--hole-distance says {hole_distance} mm: another fixture needs a new session"
        )
    if bounds is not None and tuple(bounds) != tuple(fx.bounds_mm):
        raise GuideError(
            f"{session.path} was taken with D bounds {list(fx.bounds_mm)} mm, --bounds says "
            f"{list(bounds)}: another fixture needs a new session"
        )
    named = head.meta.get("fixture_name")
    if fixture is not None and named is not None and fixture != named:
        raise GuideError(
            f"{session.path} was taken with fixture {named!r}, not {fixture!r}: "
            "another fixture needs a new session"
        )


def _check_installable(target: Path) -> None:
    """The install target's nearest existing folder must be writable (install makes the rest)."""
    if target.is_dir():
        raise GuideError(f"--install: {target} is a folder, expected the calibration file's path")
    folder = target.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir() or not os.access(folder, os.W_OK | os.X_OK):
        raise GuideError(f"--install: cannot write {target} (no permission in {folder})")


# ----------------------------------------------------------------- solve, install
def solve_and_report(
    session_path: Path,
    nominal: KinematicModel,
    out: Path,
    display: Display,
    *,
    as_json: bool,
    arm_flag: str = "--port URL",
) -> Any:
    """Solve the recorded session exactly as ``idcmmd calibrate solve`` does and report.

    Writes ``out`` only for a converged solve (else :class:`GuideError`). With
    ``as_json`` the JSON report alone goes to standard output (the progress
    display is then on standard error).
    """
    from idcmm.calibration.session import read_session
    from idcmm.calibration.solver.calibrate import calibrate_session
    from idcmm.calibration.solver.report import format_table, report_json

    session = read_session(session_path)
    cal = calibrate_session(session, nominal, seed=0)
    if as_json:
        print(report_json(cal), flush=True)
    else:
        display.line(format_table(cal))
    if not cal.result.success:  # no calibration at --out that a script could take for one
        raise GuideError(f"the solve did not converge ({cal.result.message}); {out} not written")
    write_calibration(cal.model, out)
    for item in cal.outliers:
        display.line(
            f"location {item['location']} stands out ({item['score']:.1f} σ): re-measure it? "
            f"idcmmd calibrate {arm_flag} --resume {session_path} --remeasure {item['location']}"
        )
    display.line(f"calibration written to {out}")
    return cal


def install_target(args: argparse.Namespace, workdir: Path) -> Path:
    """Where the daemon reads its calibration: --install-to, the config's file, or (emulated)
    the state folder that ``idcmmd verify --emulate`` reads."""
    if args.install_to:
        return Path(args.install_to)
    if args.config or not args.emulate:
        from idcmm.daemon.config import ConfigError, load_settings

        try:
            settings, source = load_settings(args.config)
        except ConfigError as exc:
            raise GuideError(str(exc)) from None
        spec = settings.calibration
        if spec is None or spec == "arm" or spec.startswith("preset:"):
            raise GuideError(
                f"{source or 'the daemon settings'}: `calibration` is {spec!r}, not a file; "
                "set it to a path such as /var/lib/idcmmd/calibration.json or use --install-to"
            )
        return Path(spec)
    return emulated_install_path()


def install(cal: Any, target: Path, display: Display, *, reload_pid: int | None) -> bool:
    """Put the calibration at ``target`` atomically (old file kept as ``.bak``), reload the daemon.

    Refuses a calibration that measures the held-out locations worse than
    the nominal model did.
    """
    before, after = cal.validation_before, cal.validation_after
    if not before or not after:
        display.line("not installed: no held-out locations to show the calibration is better")
        return False
    if after["mean_mm"] > before["mean_mm"]:
        display.line(
            f"not installed: held-out mean error {after['mean_mm']:.4f} mm is worse than the "
            f"nominal's {before['mean_mm']:.4f} mm — re-measure (see the outliers above)"
        )
        return False
    put_in_place(
        cal.model,
        target,
        display,
        reload_pid=reload_pid,
        why=f"held-out mean {before['mean_mm']:.4f} → {after['mean_mm']:.4f} mm",
    )
    return True


def put_in_place(
    model: KinematicModel, target: Path, display: Display, *, reload_pid: int | None, why: str
) -> None:
    """Write ``model`` to ``target`` atomically, keep the old file as ``.bak``, reload."""
    target.parent.mkdir(parents=True, exist_ok=True)
    if target.exists():
        backup = target.with_name(target.name + ".bak")
        atomic_write_text(backup, target.read_text(encoding="utf-8"))
        display.line(f"previous calibration kept as {backup}")
    write_calibration(model, target)
    display.line(f"installed {target} ({why})")
    if reload_pid is not None:
        try:
            os.kill(reload_pid, signal.SIGHUP)
        except OSError as exc:
            display.line(f"could not signal daemon {reload_pid}: {exc.strerror or exc}")
            return
        display.line(f"told idcmmd (pid {reload_pid}) to reload (SIGHUP)")
    else:
        display.line(
            "a running idcmmd that watches the file reloads it by itself; "
            "otherwise: systemctl reload idcmmd"
        )


def run_flow(args: argparse.Namespace, display: Display) -> int:
    """The guided calibration (raises :class:`GuideError` where the command exits 2)."""
    return CalibrationFlow(args, display).run()
