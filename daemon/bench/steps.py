"""The steps of a bench flow: one prompt each, derived from the session file alone.

One *step* is one reading the operator is asked for: "insert the stylus in
hole 0 of the cuboid at location 17", "repeat 3, hole 1", "cone seat place 2,
articulation 5". Whether a step is done is read from the session, never
kept in memory, so a killed run resumed from its file continues exactly
where it stopped: nothing lost, nothing doubled.
"""

from __future__ import annotations

import enum
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from idcmm.calibration.fixture import Placement
from idcmm.calibration.session import Session

if TYPE_CHECKING:
    from idcmm.calibration.fixture import SpatPlace


class StepKind(enum.StrEnum):
    """What a step records: its session record's ``kind``."""

    REPEAT = "repeat"
    INSERTION = "insertion"
    SPAT = "spat"


@dataclass(frozen=True)
class Step:
    """One insertion to ask for: a repeat or a fixture location's hole."""

    index: int  # position in the flow (seeds the emulated operator)
    kind: StepKind
    location: int
    hole: int
    placement: Placement
    validation: bool = False
    #: Return the arm to its home rest before this step (between repeats).
    from_home: bool = False

    def done_in(self, session: Session) -> bool:
        if self.kind is StepKind.REPEAT:
            return any((r.location, r.hole) == (self.location, self.hole) for r in session.repeats)
        return (self.location, self.hole) in session.insertions

    def partner(self, session: Session) -> tuple[float, ...] | None:
        """The readings of the other hole of the same location or repetition, if recorded."""
        other = 1 - self.hole
        if self.kind is StepKind.REPEAT:
            for r in session.repeats:
                if (r.location, r.hole) == (self.location, other):
                    return tuple(r.joint_deg)
            return None
        rec = session.insertions.get((self.location, other))
        return tuple(rec.joint_deg) if rec is not None else None

    def describe(self) -> str:
        """How the guide names this step (undo messages, retries)."""
        if self.kind is StepKind.REPEAT:
            return f"repeat {self.location + 1}, hole {self.hole}"
        role = "validation location" if self.validation else "location"
        return f"{role} {self.location}, hole {self.hole}"


@dataclass(frozen=True)
class SpatStep(Step):
    """One articulation at a conical seat: ``location`` is the place, ``hole`` the articulation.

    Recorded as the session's ``spat`` records; ``spat`` is the planned place
    (its point, and each articulation's stylus direction and joint angles).
    """

    spat: SpatPlace | None = None

    def done_in(self, session: Session) -> bool:
        return (self.location, self.hole) in session.spat

    def partner(self, session: Session) -> tuple[float, ...] | None:
        return None

    def describe(self) -> str:
        return f"{self.test_name} place {self.location}, articulation {self.hole}"

    @property
    def test_name(self) -> str:
        return "articulation test" if self.validation else "cone seat"

    @property
    def gamma_deg(self) -> NDArray[np.float64]:
        assert self.spat is not None
        return np.array(self.spat.articulations[self.hole].gamma_deg)


def spat_steps(
    places: Sequence[SpatPlace],
    *,
    start: int,
    validation: bool = False,
    held_out: Collection[int] = (),
) -> list[SpatStep]:
    """Every articulation of every place, in order, indexed from ``start``.

    ``validation`` marks every place as the articulation *test* (``idcmmd
    verify``); ``held_out`` only those places (the calibration's cone seat is
    training data but for the places it keeps to check the result).
    """
    steps: list[SpatStep] = []
    for p, place in enumerate(places):
        test = validation or p in held_out
        for a in range(len(place.articulations)):
            seat = _seat(place, a)
            steps.append(SpatStep(start + len(steps), StepKind.SPAT, p, a, seat, test, spat=place))
    return steps


def _seat(place: SpatPlace, k: int) -> Placement:
    """The conical seat as a one-point 'placement' (what a Step carries)."""
    a = place.articulations[k]
    holes = np.array([place.point_mm, place.point_mm])
    axis = np.array(a.axis)
    holes.setflags(write=False)
    axis.setflags(write=False)
    return Placement(holes, axis, 0.0, place.point_mm[2], a.wrist_flipped)


def next_step(steps: Sequence[Step], session: Session) -> Step | None:
    """The first step the session file does not hold yet (``None``: all done)."""
    for step in steps:
        if not step.done_in(session):
            return step
    return None


def last_recorded(steps: Sequence[Step], session: Session) -> Step | None:
    """The step an undo cancels: the latest recorded one before the next to do."""
    nxt = next_step(steps, session)
    end = steps.index(nxt) if nxt is not None else len(steps)
    for step in reversed(steps[:end]):
        if step.done_in(session):
            return step
    return None


def describe_step(step: Step) -> str:
    return step.describe()
