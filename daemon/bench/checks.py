"""Readings checked the moment they are taken: a wrong hole, a ball out of its seat.

A gross error is not noise: a stylus in the wrong hole puts a pair's holes
mm (or tens of mm) from the fixture's distance D, a ball rolled out of the
cone seat puts an articulation's tip mm from where the others put it. Each
reading is checked against the model the flow holds (the nominal while
calibrating, the calibration while verifying) before it is recorded; a
refused one is asked for again with the reason.
"""

from __future__ import annotations

import numpy as np

from idcmm.calibration.collect import Insertion
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.session import Session
from idcmm.daemon.bench.steps import SpatStep, Step

#: An articulation whose tip lies this far (mm, checking model) from its place's first is refused.
MAX_SPAT_SPREAD_MM = 25.0
#: Largest difference of the stylus direction between the two holes of a pair (degrees).
MAX_PAIR_ANGLE_DEG = 5.0


class PromptChecks:
    """The checks of one flow's readings; see the module docstring."""

    def __init__(self, *, max_distance_error_mm: float) -> None:
        self.max_error = float(max_distance_error_mm)
        #: The last accepted pair's distance off D under the checking model (mm).
        self.last_error_mm: float | None = None

    def check(
        self, model: KinematicModel, step: Step, insertion: Insertion, session: Session
    ) -> str | None:
        """``None`` to accept ``insertion`` as ``step``'s reading, else the reason not to."""
        if isinstance(step, SpatStep):
            return self._seat(model, step, insertion, session)
        return self._pair(model, step, insertion, session)

    def _seat(
        self, model: KinematicModel, step: SpatStep, insertion: Insertion, session: Session
    ) -> str | None:
        first = next((r for (p, _), r in sorted(session.spat.items()) if p == step.location), None)
        if first is None:
            return None
        tips, _ = model.tip_and_axis(np.array([first.joint_deg, insertion.joint_deg]))
        gap = float(np.linalg.norm(tips[0] - tips[1]))
        if gap > MAX_SPAT_SPREAD_MM:
            return (
                f"implausible: the tip is {gap:.1f} mm from where articulation "
                f"{first.articulation + 1} put it — is it in the same seat? Seat it again"
            )
        return None

    def _pair(
        self, model: KinematicModel, step: Step, insertion: Insertion, session: Session
    ) -> str | None:
        partner = step.partner(session)
        if partner is None:
            self.last_error_mm = None
            return None
        (p0, p1), (z0, z1) = model.tip_and_axis(np.array([partner, insertion.joint_deg]))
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
