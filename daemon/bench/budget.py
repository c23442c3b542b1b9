"""The bench-time budget of ``idcmmd calibrate`` (``--bench-minutes``, 20 by default).

A design (:class:`Design`: the counts of locations, repeats and cone-seat
places) plans a bench time by the time model (:mod:`.timing`). When it plans
more than the budget, :func:`fit_budget` takes from it, one at a time and in
this order, what buys the least accuracy per minute, never an option the
command line gave, never below its floor:

1. held-out cone-seat places, down to 1: they prove the articulation spread,
   the solve never sees them;
2. validation locations, down to 2: the same for the hole distance;
3. repeat pairs, down to 4: they measure the noise, and 4 give the same figures as 16;
4. training cone-seat places, down to 4: the articulation spread has margin;
5. training locations, down to what the solve needs to identify the arm
   (:func:`~idcmm.calibration.solver.calibrate.minimum_locations`): the hole
   distance has no margin, so these go last.

A design that is still over the budget at its floors is refused
(:class:`GuideError`), naming the given options to lower and the budget that fits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from idcmm.daemon.bench.errors import GuideError
from idcmm.daemon.bench.options import CalibrateOptions
from idcmm.daemon.bench.timing import TIME_MODEL, BenchWork, TimeModel


@dataclass(frozen=True)
class Design:
    """The counts a calibration session plans (``cone_places`` 0: no cone seat)."""

    locations: int
    validation: int
    repeats: int
    cone_places: int
    cone_held_out: int
    articulations: int

    @classmethod
    def of(cls, opts: CalibrateOptions) -> Design:
        seat = not opts.no_articulation
        return cls(
            opts.locations,
            opts.validation,
            opts.repeats,
            opts.cone_places if seat else 0,
            opts.cone_held_out if seat else 0,
            opts.articulations if seat else 0,
        )

    def work(self) -> BenchWork:
        """What :func:`~.timing.work_planned` counts for this design's steps: one cuboid
        placement a location (the repeats are taken where the first location is), two
        insertions a pair, one seat placement a place, one articulation a posture."""
        places = self.cone_places + self.cone_held_out
        return BenchWork(
            placements=self.locations + self.validation,
            insertions=2 * (self.locations + self.validation + self.repeats),
            seat_places=places,
            articulations=places * self.articulations,
        )

    def minutes(self, model: TimeModel = TIME_MODEL) -> float:
        return self.work().seconds(model) / 60


@dataclass(frozen=True)
class Trimmable:
    """One count the budget may lower: its field, how a person names one and several."""

    name: str
    noun: str
    plural: str


#: The order in which the budget takes from a design (see the module docstring).
ORDER = (
    Trimmable("cone_held_out", "held-out cone-seat place", "held-out cone-seat places"),
    Trimmable("validation", "validation location", "validation locations"),
    Trimmable("repeats", "repeat pair", "repeat pairs"),
    Trimmable("cone_places", "training cone-seat place", "training cone-seat places"),
    Trimmable("locations", "training location", "training locations"),
)
FLOORS = {"cone_held_out": 1, "validation": 2, "repeats": 4, "cone_places": 4}

#: The design counts and their flags (what ``explicit`` may name).
DESIGN_FLAGS = {f.name: "--" + f.name.replace("_", "-") for f in fields(Design)}


def needed_locations(design: Design) -> int:
    """The fewest training locations the solve could accept with this cone seat."""
    from idcmm.calibration.solver.calibrate import minimum_locations

    return minimum_locations(design.cone_places, design.articulations)


def floor(design: Design, name: str) -> int:
    """The lowest ``name`` may go (never raising what was asked)."""
    value = int(getattr(design, name))
    if name == "locations":
        return min(value, needed_locations(design))
    if name in ("cone_held_out", "cone_places") and not design.cone_places:
        return value  # no cone seat
    return min(value, FLOORS[name])


@dataclass(frozen=True)
class Budgeted:
    """A design fitted to a budget: what was asked, what is planned, what was taken."""

    asked: Design
    planned: Design
    minutes: float
    explicit: frozenset[str]

    @property
    def trimmed(self) -> dict[str, int]:
        """How many of each count the budget took (none: the design fits as asked)."""
        out = {}
        for t in ORDER:
            n = getattr(self.asked, t.name) - getattr(self.planned, t.name)
            if n:
                out[t.name] = n
        return out

    def apply(self, opts: CalibrateOptions) -> CalibrateOptions:
        return replace(opts, **{k: getattr(self.planned, k) for k in self.trimmed})

    def describe(self) -> str | None:
        """The line printed with the plan when the budget took something (else ``None``)."""
        trimmed = self.trimmed
        if not trimmed:
            return None
        named = {t.name: t for t in ORDER}
        said = [f"{n} {named[k].noun if n == 1 else named[k].plural}" for k, n in trimmed.items()]
        return (
            f"bench-time budget: {asked_as(self.asked, self.explicit)} plans "
            f"{self.asked.minutes():.1f} min, over --bench-minutes {self.minutes:g}; "
            f"{_and(said)} fewer keep it to {self.planned.minutes():.1f} min "
            f"(--bench-minutes {math.ceil(self.asked.minutes() - 1e-9)} keeps the full design)"
        )

    def to_json(self) -> dict[str, object]:
        """The session header's record of it (``meta.budget``)."""
        return {
            "bench_minutes": self.minutes,
            "asked": {f.name: getattr(self.asked, f.name) for f in fields(Design)},
            "trimmed": self.trimmed,
            "planned_minutes": round(self.planned.minutes(), 2),
            "said": self.describe(),
        }


def asked_as(design: Design, explicit: frozenset[str]) -> str:
    """How the plan line names the design asked for: its given flags, or the default."""
    given = [f"{DESIGN_FLAGS[k]} {getattr(design, k)}" for k in DESIGN_FLAGS if k in explicit]
    return f"the design asked for ({' '.join(given)})" if given else "the default design"


def _and(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def fit_budget(opts: CalibrateOptions) -> Budgeted:
    """``opts``' design within ``opts.bench_minutes`` (see the module docstring), or
    :class:`GuideError` when even its floors are over."""
    minutes = opts.bench_minutes
    if not (math.isfinite(minutes) and minutes > 0):
        raise GuideError(f"--bench-minutes: expected a positive number of minutes, got {minutes}")
    asked = design = Design.of(opts)
    limit = minutes * 60 + 1e-9
    for t in ORDER:
        if t.name in opts.explicit:
            continue
        while design.work().seconds() > limit and getattr(design, t.name) > floor(design, t.name):
            fewer = replace(design, **{t.name: getattr(design, t.name) - 1})
            if t.name == "cone_places" and fewer.locations < needed_locations(fewer):
                break  # fewer places need more locations than there are
            design = fewer
    if design.work().seconds() > limit:
        raise GuideError(refusal(asked, design, minutes, opts.explicit))
    return Budgeted(asked, design, minutes, opts.explicit)


def refusal(asked: Design, smallest: Design, minutes: float, explicit: frozenset[str]) -> str:
    """Why a budget cannot hold: the smallest design, what to lower, the budget that fits."""
    need = math.ceil(smallest.minutes() - 1e-9)
    lower = [DESIGN_FLAGS[k] for k in DESIGN_FLAGS if k in explicit]
    what = f"lower {' or '.join(lower)} or raise" if lower else "raise"
    rest = " with the defaults at their floors" if lower else " at its floors"
    return (
        f"--bench-minutes {minutes:g}: {asked_as(asked, explicit)}{rest} "
        f"({smallest.locations} + {smallest.validation} locations, {smallest.repeats} repeat "
        f"pairs, {smallest.cone_places} + {smallest.cone_held_out} cone-seat places) plans "
        f"{smallest.minutes():.1f} min; {what} --bench-minutes to {need}"
    )
