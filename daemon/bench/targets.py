"""Stopping a calibration early: its predicted held-out figures against the technician's targets.

``--target-hole-mm`` is the RMS hole-distance error a held-out pair may have,
``--target-articulation-mm`` the RMS distance of an articulation's tip from
its place's mean. After each training location (from
:data:`MIN_LOCATIONS` on) and each training place of the cone seat (from
:data:`MIN_PLACES` on) the checks' running fit (:mod:`.running`) predicts
that figure at the poses recorded so far: the noise it sees plus its own
uncertainty, the weak directions held by its prior counting in full. Once
the prediction reaches the target the flow offers to skip the rest of that
part of the plan (``--yes`` skips it), and goes on with the held-out part: the
validation locations and the held-out places are always taken, they are the
proof. Without a target (the default) the plan is taken whole.

The decision is kept by the session itself: a resumed session that holds a
reading of a later part stopped the earlier one, and is not asked again (the
flow drops the steps of that part it never took, and takes again only those
a ``--remeasure`` or a review undid).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from idcmm.calibration.session import Session
from idcmm.daemon.bench.display import Display
from idcmm.daemon.bench.running import RunningFit
from idcmm.daemon.bench.steps import Step

#: Training locations before a hole target is judged.
MIN_LOCATIONS = 10
#: Training places of the cone seat before an articulation target is judged.
MIN_PLACES = 3


@dataclass(frozen=True)
class Prediction:
    """A predicted figure (mm) beside its target and the noise floor under it."""

    what: str
    predicted_mm: float
    floor_mm: float
    target_mm: float
    after: str

    def describe(self) -> str:
        return (
            f"after {self.after} the predicted {self.what} is {self.predicted_mm:.3f} mm "
            f"(noise alone {self.floor_mm:.3f} mm), the target {self.target_mm:.3f} mm"
        )


def hole_prediction(fit: RunningFit, session: Session, target_mm: float) -> Prediction | None:
    """The held-out hole-pair prediction, once :data:`MIN_LOCATIONS` training pairs are in."""
    q0, q1, locs = session.pairs(validation=False)
    if len(locs) < MIN_LOCATIONS:
        return None
    rms, floor = fit.predicted_pair_mm((q0, q1), session.hole_distance_mm)
    return Prediction("held-out hole error", rms, floor, target_mm, f"{len(locs)} locations")


def seat_prediction(
    fit: RunningFit, session: Session, training: Sequence[int], target_mm: float
) -> Prediction | None:
    """The articulation spread prediction, once :data:`MIN_PLACES` training places are in."""
    places = [q for p, (_, q) in session.spat_readings().items() if p in training]
    if len(places) < MIN_PLACES:
        return None
    rms, floor = fit.predicted_spread_mm(places)
    return Prediction("articulation spread", rms, floor, target_mm, f"{len(places)} places")


class EarlyStop:
    """The ``stop()`` of one phase of the plan (:class:`~idcmm.daemon.bench.engine.Phase`).

    ``predict()`` gives the prediction (``None``: not yet judged),
    ``skip(steps)`` takes the skipped steps out of the flow's plan.
    """

    def __init__(
        self,
        phase: Sequence[Step],
        session: Callable[[], Session],
        predict: Callable[[], Prediction | None],
        display: Display,
        skip: Callable[[list[Step]], None],
    ) -> None:
        self.phase = list(phase)
        self.session, self.predict = session, predict
        self.display, self.skip = display, skip
        self.declined = False
        #: The prediction that stopped the phase (``None``: not stopped, or stopped before).
        self.reached: Prediction | None = None

    def __call__(self) -> bool:
        session = self.session()
        left = [s for s in self.phase if not s.done_in(session)]
        if not left or self.declined:
            return False
        found = self.predict()
        if found is None or found.predicted_mm > found.target_mm:
            return False
        self.display.line(found.describe())
        if not self.display.ask(f"skip the {len(left)} readings left of this part?", True):
            self.declined = True
            return False
        self.reached = found
        self.skip(left)
        return True
