"""The guided calibration's session: its plan, its steps, and reopening it with ``--resume``.

A new session gets the whole plan in its header (the hole-pair locations,
the cone-seat places and their articulations, the seed, the options that
shape its outcome), so that a resumed run prompts exactly what the first
would have, and ``calibrate solve`` needs nothing but the file. A resumed
one is refused when it is another fixture's or another arm's.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from idcmm.calibration.fixture import SpatPlace
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.planning.articulations import plan_cone_seats
from idcmm.calibration.planning.design import Plan, make_plan
from idcmm.calibration.session import Session, SessionWriter
from idcmm.daemon.bench.errors import GuideError
from idcmm.daemon.bench.options import CalibrateOptions, Remembered
from idcmm.daemon.bench.steps import Step, StepKind, spat_steps

if TYPE_CHECKING:
    from idcmm.daemon.bench.budget import Budgeted

log = logging.getLogger(__name__)

TOOL = "idcmmd calibrate"
DEFAULT_HOLE_DISTANCE_MM = 40.05
DEFAULT_BOUNDS_MM = (39.80, 40.20)


@dataclass(frozen=True)
class CalibrationPlan:
    """What a calibration session measures: hole pairs, repeats, cone-seat places."""

    plan: Plan
    repeats: int
    cone_seats: tuple[SpatPlace, ...]
    #: Cone-seat places kept out of the solve, to check its articulation spread.
    held_out_places: tuple[int, ...]


# ----------------------------------------------------------------------- options
def parse_bounds(text: str | None) -> tuple[float, float] | None:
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


def parse_heights(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise GuideError(f"--heights: expected mm values like 30,80, got {text!r}") from None
    if not values:
        raise GuideError("--heights: name at least one plate height")
    return values


def parse_locations(text: str | None) -> list[int]:
    if not text:
        return []
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise GuideError(
            f"--remeasure: expected location numbers like 17,23, got {text!r}"
        ) from None


def parse_articulations(text: str | None) -> list[tuple[int, int]]:
    """``--remeasure-articulation PLACE:ART,...`` as (place, articulation) pairs."""
    if not text:
        return []
    try:
        pairs = [v.split(":") for v in text.split(",") if v.strip()]
        return [(int(p), int(a)) for p, a in pairs]
    except ValueError:
        raise GuideError(
            f"--remeasure-articulation: expected place:articulation like 2:5,3:0, got {text!r}"
        ) from None


def check_counts(opts: CalibrateOptions) -> None:
    """Refuse counts and combinations that cannot make a calibration (before anything starts)."""
    if opts.locations < 2:
        raise GuideError(f"--locations: at least 2 are needed to solve, got {opts.locations}")
    if opts.validation < 0 or opts.repeats < 0:
        raise GuideError("--validation and --repeats must not be negative")
    if opts.remeasure and not opts.bench.resume:
        raise GuideError("--remeasure needs --resume SESSION")
    if opts.remeasure_articulation and not opts.bench.resume:
        raise GuideError("--remeasure-articulation needs --resume SESSION")
    if opts.install.install and opts.no_solve:
        raise GuideError("--install needs a solved calibration; drop --no-solve")
    if opts.cone_places < 1 or opts.articulations < 2:
        raise GuideError("--cone-places: at least 1; --articulations: at least 2")
    if opts.cone_held_out < 0:
        raise GuideError("--cone-held-out must not be negative")
    for flag, value in (
        ("--target-hole-mm", opts.target_hole_mm),
        ("--target-articulation-mm", opts.target_articulation_mm),
    ):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise GuideError(f"{flag}: expected a positive number of mm, got {value}")
    if not opts.no_solve and not opts.bench.resume:
        check_identifiable(opts)


def check_identifiable(opts: CalibrateOptions) -> None:
    """Refuse, before anything is measured, a plan the solve could only refuse (issue 18)."""
    from idcmm.calibration.solver.calibrate import minimum_locations

    places = 0 if opts.no_articulation else opts.cone_places
    need = minimum_locations(places, opts.articulations if places else 0)
    if opts.locations < need:
        seat = "no cone seat" if not places else f"{places} cone-seat places"
        raise GuideError(
            f"--locations {opts.locations}: with {seat} the arm's parameters outnumber what "
            f"{opts.locations} locations measure, and the solve would refuse the session; "
            f"plan at least {need} (the default plans {CalibrateOptions.locations})"
        )


# ------------------------------------------------------------------------- steps
def make_steps(cal: CalibrationPlan) -> list[Step]:
    """Repeats (one placement, home rest in between), every planned location, the cone seat."""
    steps: list[Step] = []
    plan = cal.plan
    fixed = plan.training[0].placement
    for r in range(cal.repeats):
        for hole in (0, 1):
            steps.append(Step(len(steps), StepKind.REPEAT, r, hole, fixed, False, hole == 0))
    for loc in plan.locations:
        for hole in (0, 1):
            steps.append(
                Step(
                    len(steps),
                    StepKind.INSERTION,
                    loc.location,
                    hole,
                    loc.placement,
                    loc.validation,
                )
            )
    steps.extend(spat_steps(cal.cone_seats, start=len(steps), held_out=cal.held_out_places))
    return steps


def in_plan(plan: Plan, location: int) -> bool:
    return any(p.location == location for p in plan.locations)


# ---------------------------------------------------------------------- sessions
def resumed_plan(
    opts: CalibrateOptions, writer: SessionWriter, nominal: KinematicModel
) -> CalibrationPlan:
    """A reopened session's plan from its header, after checking it is this fixture's
    (the caller has checked it is this arm's); ``--remeasure`` locations and
    ``--remeasure-articulation`` cone-seat records are undone. Closes ``writer``
    when it refuses."""
    path = writer.path
    try:
        check_fixture(writer.session, opts.hole_distance, parse_bounds(opts.bounds), opts.fixture)
        meta = writer.session.header.meta
        cal = plan_of(writer.session)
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
    for loc in parse_locations(opts.remeasure):
        if not in_plan(cal.plan, loc):
            writer.close()
            raise GuideError(f"--remeasure: location {loc} is not in this session's plan")
        for hole in (0, 1):
            if (loc, hole) in writer.session.insertions:
                writer.undo(kind="insertion", location=loc, hole=hole)
    for place, art in parse_articulations(opts.remeasure_articulation):
        if (place, art) not in writer.session.spat:
            writer.close()
            raise GuideError(
                f"--remeasure-articulation: place {place} has no articulation {art} in this session"
            )
        writer.undo_spat(place=place, articulation=art)
    return cal


def plan_of(session: Session) -> CalibrationPlan:
    """The plan a session's header records (``KeyError``/``ValueError`` if it is not one)."""
    meta = session.header.meta
    return CalibrationPlan(
        Plan.from_json(meta["plan"]),
        int(meta["repeats"]),
        tuple(SpatPlace.from_json(p) for p in meta.get("cone_seats", ())),
        tuple(int(p) for p in meta.get("held_out_places", ())),
    )


def new_session(
    opts: CalibrateOptions,
    path: Path,
    identity: dict[str, str],
    nominal: KinematicModel,
    planning: KinematicModel,
    *,
    seed: int,
    remembered: Remembered,
    emulated: bool,
    counts_per_rev: tuple[int, ...] | None = None,
    budget: Budgeted | None = None,
) -> tuple[SessionWriter, CalibrationPlan]:
    """Plan the session (holes for conditioning, cone-seat places) and create its file.

    ``counts_per_rev`` (the arm's encoders) goes into the header for the solve's noise model;
    ``budget`` (what ``--bench-minutes`` took from ``opts``, already applied) as ``meta.budget``.
    """
    d = opts.hole_distance
    bounds = parse_bounds(opts.bounds)
    hole_distance = d if d is not None else DEFAULT_HOLE_DISTANCE_MM
    lo, hi = bounds or DEFAULT_BOUNDS_MM
    if not (hole_distance > 0 and lo <= hole_distance <= hi):
        raise GuideError(
            f"--hole-distance/--bounds: D = {hole_distance} mm must be positive and lie "
            f"within the bounds [{lo}, {hi}] mm"
        )
    heights = parse_heights(opts.heights)
    plan = make_plan(
        nominal,
        locations=opts.locations,
        validation=opts.validation,
        seed=seed,
        heights_mm=heights,
        hole_distance_mm=hole_distance,
    )
    seats: tuple[SpatPlace, ...] = ()
    if not opts.no_articulation:
        seats = plan_cone_seats(  # the planner's last places, the least informative, held out
            planning,
            places=opts.cone_places + opts.cone_held_out,
            articulations=opts.articulations,
            seed=seed,
            heights_mm=heights,
        )
    held = tuple(range(opts.cone_places, len(seats)))
    cal = CalibrationPlan(plan, opts.repeats, seats, held)
    meta = session_meta(opts, cal, nominal, remembered=remembered, emulated=emulated)
    if budget is not None:
        meta["budget"] = budget.to_json()
    try:
        writer = SessionWriter.create(
            path,
            hole_distance_mm=hole_distance,
            bounds_mm=bounds or DEFAULT_BOUNDS_MM,
            arm=identity,
            meta=meta,
            counts_per_rev=counts_per_rev,
        )
    except FileExistsError:
        raise GuideError(f"{path} exists: continue it with --resume {path}") from None
    return writer, cal


def session_meta(
    opts: CalibrateOptions,
    cal: CalibrationPlan,
    nominal: KinematicModel,
    *,
    remembered: Remembered,
    emulated: bool,
) -> dict[str, Any]:
    return {
        "tool": TOOL,
        "fixture_name": opts.fixture,
        "repeats": cal.repeats,
        "locations": opts.locations,
        "validation": opts.validation,
        "emulated": emulated,
        "nominal_digest": nominal.digest(),
        "plan": cal.plan.to_json(),
        "articulation": bool(cal.cone_seats),
        "cone_seats": [p.to_json() for p in cal.cone_seats],
        "held_out_places": list(cal.held_out_places),
        "options": remembered.to_json(),
    }


def check_fixture(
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
