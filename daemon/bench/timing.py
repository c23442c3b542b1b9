"""Bench time: what a guided flow costs the technician, by a documented time model.

The time model (:class:`TimeModel`, docs/calibration.md "Bench time") counts
four things a person does at the fixture, each at a fixed cost:

* a **cuboid placement** (20 s): the cuboid moved to a new location and
  clamped, the wrist posture taken — each location's hole 0, a location taken
  again after a review, and once for the repeats' one placement;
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

from collections.abc import Sequence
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
    repeats = any(s.kind is StepKind.REPEAT for s in steps)
    spat = [s for s in steps if isinstance(s, SpatStep)]
    holes = [s for s in steps if not isinstance(s, SpatStep)]
    locations = sum(1 for s in holes if s.kind is StepKind.INSERTION and s.hole == 0)
    return BenchWork(
        placements=locations + int(repeats),
        insertions=len(holes),
        seat_places=sum(1 for s in spat if s.hole == 0),
        articulations=len(spat),
    )


def work_done(session: Session) -> BenchWork:
    """The work the session's log shows: every record (undone ones too) and every reading
    refused at the prompt (a review refuses a reading already counted)."""
    placements = insertions = articulations = 0
    places: set[int] = set()
    for r in session.log:
        if isinstance(r, InsertionRecord):
            insertions += 1
            placements += r.hole == 0
        elif isinstance(r, RepeatRecord):
            insertions += 1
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
    repeats = any(isinstance(r, RepeatRecord) for r in session.log)
    return BenchWork(placements + int(repeats), insertions, len(places), articulations)


def time_model_json(model: TimeModel = TIME_MODEL) -> dict[str, float]:
    return asdict(model)
