"""The guided calibration behind ``idcmmd calibrate``, from the arm to the daemon.

1. connect and identify the arm, take the nominal model from its EEPROM (or
   ``--nominal``), make sure it counts from its home pose;
2. repeatability: one placement measured ``--repeats`` times, returning to
   the home rest in between, so the solver knows the noise;
3. training and validation locations, in the order of the plan
   (:mod:`idcmm.calibration.plan`): where the cuboid goes, which wrist
   posture, hole 0, hole 1 — each a still pedal press, each checked against
   the nominal model and recorded before the next prompt;
4. solve with the default method (:func:`idcmm.calibration.solve.calibrate_session`,
   as ``idcmmd calibrate solve`` does), print the report, write the
   calibration file; ``--install`` puts it where the daemon reads it.

``--emulate`` runs the same flow against an emulated arm (nominal Table 1 in
its EEPROM, true Table 2 in its joints) whose virtual operator does what the
prompts say.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import tempfile
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from idcmm.calibration.collect import Insertion
from idcmm.calibration.files import atomic_write_text
from idcmm.calibration.model import KinematicModel, load_preset
from idcmm.calibration.plan import (
    Plan,
    condition_number,
    describe_placement,
    location_jacobians,
    make_plan,
)
from idcmm.calibration.session import Session, SessionWriter

from .guide import (
    Display,
    GuideError,
    HumanOperator,
    Operator,
    Outcome,
    Step,
    check_homed,
    collect,
    connect,
    emulated_arm,
    next_step,
)

log = logging.getLogger(__name__)

TOOL = "idcmmd calibrate"
DEFAULT_HOLE_DISTANCE_MM = 40.05
DEFAULT_BOUNDS_MM = (39.80, 40.20)
#: Emulated arms get this serial unless --emulate-serial names another.
EMULATED_SERIAL = "EMU-PAPER"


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
def _steps(plan: Plan, repeats: int) -> list[Step]:
    """Repeats first (one placement, home rest in between), then every planned location."""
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
    return steps


def _meta(args: argparse.Namespace, plan: Plan, nominal: KinematicModel) -> dict[str, Any]:
    return {
        "tool": TOOL,
        "fixture_name": args.fixture,
        "repeats": args.repeats,
        "locations": args.locations,
        "validation": args.validation,
        "emulated": bool(args.emulate),
        "nominal_digest": nominal.digest(),
        "plan": plan.to_json(),
    }


def open_session(
    args: argparse.Namespace, path: Path, arm_identity: dict[str, str], nominal: KinematicModel
) -> tuple[SessionWriter, Plan, int]:
    """Create the session file, or reopen ``--resume`` after checking it is this arm's."""
    d = args.hole_distance
    bounds = _bounds(args.bounds)
    if args.resume:
        writer = SessionWriter.resume(path)
        try:
            _check_resumable(writer.session, arm_identity, d, bounds, args.fixture)
            meta = writer.session.header.meta
            plan = Plan.from_json(meta["plan"])
            repeats = int(meta["repeats"])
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
        for w in writer.session.warnings:
            log.warning("%s", w)
        for loc in _locations(args.remeasure):
            if not _in_plan(plan, loc):
                writer.close()
                raise GuideError(f"--remeasure: location {loc} is not in this session's plan")
            for hole in (0, 1):
                if (loc, hole) in writer.session.insertions:
                    writer.undo(kind="insertion", location=loc, hole=hole)
        return writer, plan, repeats
    hole_distance = d if d is not None else DEFAULT_HOLE_DISTANCE_MM
    lo, hi = bounds or DEFAULT_BOUNDS_MM
    if not (hole_distance > 0 and lo <= hole_distance <= hi):
        raise GuideError(
            f"--hole-distance/--bounds: D = {hole_distance} mm must be positive and lie "
            f"within the bounds [{lo}, {hi}] mm"
        )
    plan = make_plan(
        nominal,
        locations=args.locations,
        validation=args.validation,
        seed=args.seed or 0,
        heights_mm=_heights(args.heights),
        hole_distance_mm=hole_distance,
    )
    try:
        writer = SessionWriter.create(
            path,
            hole_distance_mm=hole_distance,
            bounds_mm=bounds or DEFAULT_BOUNDS_MM,
            arm=arm_identity,
            meta=_meta(args, plan, nominal),
        )
    except FileExistsError:
        raise GuideError(f"{path} exists: continue it with --resume {path}") from None
    return writer, plan, args.repeats


def _check_resumable(
    session: Session,
    arm: dict[str, str],
    hole_distance: float | None,
    bounds: tuple[float, float] | None,
    fixture: str | None,
) -> None:
    """Refuse to continue another arm's or another fixture's session."""
    head = session.header
    had = head.arm.get("serial")
    if had is not None and had != arm.get("serial"):
        raise GuideError(
            f"{session.path} belongs to the arm with serial {had}; the connected arm is "
            f"serial {arm.get('serial')}: start a new session for this arm"
        )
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


# ------------------------------------------------------------------ the prompts
class Flow:
    """Prompts, plausibility checks and the progress line of one calibration session."""

    def __init__(
        self,
        nominal: KinematicModel,
        plan: Plan,
        steps: list[Step],
        writer: SessionWriter,
        *,
        max_distance_error_mm: float,
        plate_mm: float,
    ) -> None:
        self.nominal = nominal
        self.plan = plan
        self.steps = steps
        self.writer = writer
        self.max_error = max_distance_error_mm
        self.plate_mm = plate_mm
        self.last_error_mm: float | None = None
        self.n_train = len(plan.training)
        self.n_valid = len(plan.validation)

    @property
    def hole_distance(self) -> float:
        return self.writer.session.hole_distance_mm

    def prompt(self, step: Step, attempt: int) -> str:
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
        if step.validation:
            head = f"Validation location {k - self.n_train + 1} of {self.n_valid}"
        else:
            head = f"Location {k + 1} of {self.n_train}"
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

    def check(self, step: Step, insertion: Insertion, session: Session) -> str | None:
        """Reject an insertion its partner hole makes implausible under the nominal model."""
        partner = step.partner(session)
        if partner is None:
            self.last_error_mm = None
            return None
        (p0, p1), (z0, z1) = self.nominal.tip_and_axis(np.array([partner, insertion.joint_deg]))
        dist = float(np.linalg.norm(p0 - p1))
        angle = float(np.degrees(np.arccos(np.clip(z0 @ z1, -1.0, 1.0))))
        err = dist - self.hole_distance
        if abs(err) > self.max_error:
            other = 1 - step.hole
            return (
                f"implausible: the holes come out {dist:.2f} mm apart under the nominal model, "
                f"the fixture's are {self.hole_distance:.2f} mm — is the stylus in hole "
                f"{step.hole}? Insert again (if hole {other} was the wrong one, undo it)"
            )
        if angle > 5.0:
            return (
                f"implausible: the stylus leans {angle:.1f}° differently than in hole "
                f"{1 - step.hole} — hold it along the hole's axis and insert again"
            )
        self.last_error_mm = err
        return None

    def progress(self, outcome: Outcome) -> str | None:
        session = self.writer.session
        if outcome.kind in ("refused", "rejected", "nothing-to-undo") or outcome.step is None:
            return None  # the reason is on the line above; nothing changed
        if outcome.kind == "recorded" and outcome.step.partner(session) is None:
            return None  # the first hole of a pair changes nothing worth a line
        if outcome.step.kind == "repeat":
            done = len(session.repeat_pairs()[1])
            text = f"repeatability: {done}/{self.count('repeat')} pairs"
            if self.last_error_mm is not None:
                text += f" · last hole distance {self.last_error_mm:+.3f} mm off D (nominal)"
            return text
        train = session.complete_locations(validation=False)
        valid = session.complete_locations(validation=True)
        placed = [self.plan.by_location(loc).placement for loc in train if _in_plan(self.plan, loc)]
        spacer = sum(1 for p in placed if abs(p.height_mm - self.plate_mm) > 1e-6)
        flipped = sum(1 for p in placed if p.wrist_flipped)
        q0, q1, _ = session.pairs(train)
        cond = condition_number(location_jacobians(self.nominal, q0, q1), self.plan.identifiable)
        text = (
            f"locations {len(train)}/{self.n_train} + validation {len(valid)}/{self.n_valid}"
            f" · plate {len(placed) - spacer}, spacer {spacer}, wrist over {flipped}"
            f" · condition {_cond(cond)} over {len(self.plan.identifiable)} parameters"
        )
        if self.last_error_mm is not None and outcome.kind == "recorded":
            text += f" · last pair {self.last_error_mm:+.3f} mm off D (nominal)"
        return text

    def repeatability_line(self, display: Display) -> None:
        if self.count("repeat"):
            display.line(self.repeatability())

    def repeatability(self) -> str:
        r0, r1 = self.writer.session.repeat_pairs()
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


def _in_plan(plan: Plan, location: int) -> bool:
    return any(p.location == location for p in plan.locations)


def _cond(c: float) -> str:
    return "∞ (more locations needed)" if not np.isfinite(c) else f"{c:.3g}"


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

    With ``as_json`` the JSON report alone goes to standard output (the
    progress display is then on standard error).
    """
    from idcmm.calibration.report import format_table, report_json
    from idcmm.calibration.session import read_session
    from idcmm.calibration.solve import calibrate_session

    session = read_session(session_path)
    cal = calibrate_session(session, nominal, method="spsa+lm", seed=0)
    cal.model.save(out)
    if as_json:
        print(report_json(cal), flush=True)
    else:
        display.line(format_table(cal))
    for item in cal.outliers:
        display.line(
            f"location {item['location']} stands out ({item['score']:.1f} σ): re-measure it? "
            f"idcmmd calibrate {arm_flag} --resume {session_path} --remeasure {item['location']}"
        )
    display.line(f"calibration written to {out}")
    return cal


def install_target(args: argparse.Namespace, workdir: Path) -> Path:
    """Where the daemon reads its calibration: --install-to, the config's file, or a temp dir."""
    if args.install_to:
        return Path(args.install_to)
    if args.config or not args.emulate:
        from .config import ConfigError, load_settings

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
    return workdir / "installed" / "calibration.json"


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
    target.parent.mkdir(parents=True, exist_ok=True)
    if target.exists():
        backup = target.with_name(target.name + ".bak")
        atomic_write_text(backup, target.read_text(encoding="utf-8"))
        display.line(f"previous calibration kept as {backup}")
    cal.model.save(target)
    display.line(
        f"installed {target} (held-out mean {before['mean_mm']:.4f} → {after['mean_mm']:.4f} mm)"
    )
    if reload_pid is not None:
        try:
            os.kill(reload_pid, signal.SIGHUP)
        except OSError as exc:
            display.line(f"could not signal daemon {reload_pid}: {exc.strerror or exc}")
            return True
        display.line(f"told idcmmd (pid {reload_pid}) to reload (SIGHUP)")
    else:
        display.line(
            "a running idcmmd that watches the file reloads it by itself; "
            "otherwise: systemctl reload idcmmd"
        )
    return True


# --------------------------------------------------------------------- the flow
@contextmanager
def arm_for(args: argparse.Namespace, stack: ExitStack) -> Iterator[tuple[Any, Operator, Any]]:
    """The open arm, who operates it, and its info, from ``--port`` or ``--emulate``.

    Shared with ``idcmmd verify``. ``args`` needs ``port``, ``emulate``,
    ``baud``, ``seed`` and ``emulate_serial``; an ``operator_hook`` default
    (callable) may wrap the emulated operator.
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
        hook = getattr(args, "operator_hook", None)  # tests and `verify` wrap the operator
        operator = hook(operator) if hook is not None else operator
        url: str = path
    else:
        if not args.port:
            raise GuideError("no arm: pass --port URL (e.g. /dev/microscribe) or --emulate")
        url = args.port
        operator = HumanOperator()
    arm, info = connect(url, baudrate=args.baud)
    try:
        yield arm, operator, info
    finally:
        arm.close()


_arm_for = arm_for  # the name `idcmmd verify` first imported


def _default_paths(args: argparse.Namespace) -> tuple[Path, Path]:
    """(session file, working folder for outputs)."""
    if args.resume:
        p = Path(args.resume)
        return p, p.parent
    if args.session:
        p = Path(args.session)
        return p, p.parent
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    folder = Path(tempfile.mkdtemp(prefix="idcmm-calibrate-")) if args.emulate else Path.cwd()
    return folder / f"session-{stamp}.jsonl", folder


def _resume_seed(args: argparse.Namespace) -> None:
    """A resumed session keeps its plan's seed (the emulated operator's too)."""
    from idcmm.calibration.session import read_session

    try:
        seed = int(read_session(args.resume).header.meta["plan"]["seed"])
    except (KeyError, TypeError, ValueError):
        return  # open_session explains what is wrong with the file
    if args.seed is not None and args.seed != seed:
        raise GuideError(f"{args.resume} was planned with --seed {seed}, not {args.seed}")
    args.seed = seed


def run_flow(args: argparse.Namespace, display: Display) -> int:
    _check_counts(args)
    if args.resume:
        _resume_seed(args)
    session_path, workdir = _default_paths(args)
    args.session_path = session_path
    t_start = time.monotonic()
    with ExitStack() as stack, arm_for(args, stack) as (arm, operator, info):
        identity = info.identity()
        display.line(
            f"arm: {info.product_name} {info.model_name} serial {info.serial} ({info.version}), "
            f"counts/rev {list(info.counts_per_rev)}"
        )
        if args.nominal:
            nominal = KinematicModel.load(args.nominal)
            display.line(f"nominal model: {args.nominal} ({nominal.digest()})")
        else:
            from .service import calibration_from_arm

            nominal = calibration_from_arm(info).model
            display.line(f"nominal model: the arm's own EEPROM parameters ({nominal.digest()})")
        check_homed(arm, display, home_now=args.home, homed=getattr(info, "homed", None))
        writer, plan, repeats = open_session(args, session_path, identity, nominal)
        stack.callback(writer.close)
        steps = _steps(plan, repeats)
        heights = plan.heights_mm
        flow = Flow(
            nominal,
            plan,
            steps,
            writer,
            max_distance_error_mm=args.max_distance_error,
            plate_mm=heights[0],
        )
        done = sum(1 for s in steps if s.done_in(writer.session))
        verb = "resuming" if args.resume else "recording"
        display.line(f"{verb} {session_path}: {done} of {len(steps)} insertions already recorded")
        display.line(
            f"plan: {len(plan.training)} training + {len(plan.validation)} validation locations "
            f"on {len(heights)} height(s) {list(heights)} mm, wrist alternately turned over; "
            f"predicted condition number {_cond(plan.predicted_condition[-1])} over "
            f"{len(plan.identifiable)} identifiable parameters"
        )
        repeat_steps = [s for s in steps if s.kind == "repeat"]
        guide = collect(
            arm,
            writer,
            display,
            operator,
            [(repeat_steps, flow.repeatability_line), (steps, None)],
            prompt=flow.prompt,
            progress=flow.progress,
            check=flow.check,
            emulated=args.emulate,
            interactive=not args.yes,
            window_s=args.window_s,
            max_spread_deg=args.max_spread_deg,
        )
        assert next_step(steps, writer.session) is None
        display.line(guide.summary(len(steps), "insertions", time.monotonic() - t_start))
    if args.no_solve:
        display.line(f"session complete: solve it with `idcmmd calibrate solve {session_path} ...`")
        return 0
    out = Path(args.out) if args.out else workdir / (session_path.stem + "-calibration.json")
    arm_flag = "--emulate" if args.emulate else f"--port {args.port}"
    cal = solve_and_report(
        session_path, nominal, out, display, as_json=args.json, arm_flag=arm_flag
    )
    status = 0
    if args.install:
        target = install_target(args, workdir)
        if not install(cal, target, display, reload_pid=args.reload_pid):
            status = 1
    display.line(f"total {time.monotonic() - t_start:.1f} s")
    return status
