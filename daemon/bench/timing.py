"""Bench time: what a guided flow costs the technician, by a documented time model.

The time model (:class:`TimeModel`, docs/calibration.md "Bench time") counts
four things a person does at the fixture, each at a fixed cost:

* a **cuboid placement** (20 s): the cuboid moved to a new location and
  clamped, the wrist posture taken — each time a hole reading is at another
  placement than the one before it: each location, a location taken again
  after the flow moved on, the repeats' one placement (the first location is
  where the repeats were, so the cuboid stays and that is one placement);
* an **insertion** (6 s): the stylus in a hole, held still, the pedal — every
  hole reading, repeats included (their return to the home rest is in the 6 s),
  and every re-take of a refused one;
* a **seat placement** (20 s): the cone seat moved to a new place;
* an **articulation** (5 s): the stylus swung to the next posture with the
  ball in the seat, the pedal — and every re-take.

:func:`work_planned` counts a flow's steps (the estimate printed with the plan),
:func:`work_done` what the session's log shows was done, refusals and re-takes
included (the figure printed at the end). Both go in the ``--json`` report's
``bench`` section, beside the clock time of the collection (an emulated
operator is much faster than a person; the model is what a person takes).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from idcmm.calibration.session import InsertionRecord, RepeatRecord, Session, SpatRecord
from idcmm.daemon.bench.checks import RefusalKind
from idcmm.daemon.bench.steps import SpatStep, Step, StepKind


@dataclass(frozen=True)
class TimeModel:
    """Seconds per unit of bench work (see the module docstring)."""

    placement_s: float = 20.0
    insertion_s: float = 6.0
    seat_place_s: float = 20.0
    articulation_s: float = 5.0


TIME_MODEL = TimeModel()


@dataclass(frozen=True)
class BenchWork:
    """Counts of the bench work of a flow (planned or done)."""

    placements: int = 0
    insertions: int = 0
    seat_places: int = 0
    articulations: int = 0

    def seconds(self, model: TimeModel = TIME_MODEL) -> float:
        return (
            self.placements * model.placement_s
            + self.insertions * model.insertion_s
            + self.seat_places * model.seat_place_s
            + self.articulations * model.articulation_s
        )

    def describe(self, model: TimeModel = TIME_MODEL) -> str:
        parts = [
            (self.placements, "cuboid placement"),
            (self.insertions, "insertion"),
            (self.seat_places, "seat placement"),
            (self.articulations, "articulation"),
        ]
        said = ", ".join(f"{n} {what}{'s' if n != 1 else ''}" for n, what in parts if n)
        return f"{said or 'nothing'}: {self.seconds(model) / 60:.1f} min by the time model"

    def to_json(self, model: TimeModel = TIME_MODEL) -> dict[str, Any]:
        return {**asdict(self), "seconds": round(self.seconds(model), 1)}


def work_planned(steps: Sequence[Step]) -> BenchWork:
    """The work of taking every one of ``steps`` once, without a slip."""
    spat = [s for s in steps if isinstance(s, SpatStep)]
    holes = [s for s in steps if not isinstance(s, SpatStep)]
    return BenchWork(
        placements=_moves(s.placement for s in holes),
        insertions=len(holes),
        seat_places=sum(1 for s in spat if s.hole == 0),
        articulations=len(spat),
    )


def work_done(session: Session, steps: Sequence[Step]) -> BenchWork:
    """The work the session's log shows: every record (undone ones too) and every reading
    refused at the prompt (a review refuses a reading already counted). A placement is
    counted each time a hole record is at another of ``steps``' placements than the one
    before it (a record no step names: at its location's own, the repeats at one)."""
    where: dict[tuple[bool, int, int], object] = {
        (s.kind is StepKind.REPEAT, s.location, s.hole): s.placement
        for s in steps
        if not isinstance(s, SpatStep)
    }
    insertions = articulations = 0
    places: set[int] = set()
    at: list[object] = []
    for r in session.log:
        if isinstance(r, InsertionRecord | RepeatRecord):
            insertions += 1
            repeat = isinstance(r, RepeatRecord)
            own = where.setdefault((repeat, -1 if repeat else r.location, -1), object())
            at.append(where.get((repeat, r.location, r.hole), own))
        elif isinstance(r, SpatRecord):
            articulations += 1
            places.add(r.place)
    for f in session.refusals:
        if RefusalKind.of(f.reason) is RefusalKind.REVIEW:
            continue
        if f.refused == "spat":
            articulations += 1
        else:
            insertions += 1
    return BenchWork(_moves(at), insertions, len(places), articulations)


def _moves(placements: Iterable[object]) -> int:
    """How often the cuboid is put somewhere: each change of placement (the same object:
    the steps of one placement share it)."""
    count, last = 0, None
    for p in placements:
        if p is not last:
            count, last = count + 1, p
    return count


def time_model_json(model: TimeModel = TIME_MODEL) -> dict[str, float]:
    return asdict(model)
