"""The fixture's vocabulary: cuboid placements, cone-seat places, articulations.

A leaf: the planners, the simulator, the verification and the bench flows all
speak of the same placements and places, so they live here, apart from every
module that plans, simulates or judges them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from idcmm.calibration.model import N_JOINTS

#: The paper's fixture: hole distance D and the bounds the solver keeps it in (mm).
PAPER_HOLE_DISTANCE_MM = 40.05


PAPER_BOUNDS_MM = (39.80, 40.20)


#: The stylus pointing straight down, into a hole in a horizontal plate.
DOWN = np.array([0.0, 0.0, -1.0])


@dataclass(frozen=True, eq=False)
class Placement:
    """One placement of the two-hole cuboid, in the arm's base frame.

    Compared by identity (its fields are arrays); compare ``to_json()`` for values.

    ``holes_mm`` (2, 3): where the stylus tip sits in hole 0 and hole 1,
    ``hole_distance_mm`` apart; ``axis`` (3,): the unit stylus axis z6 when
    inserted (both holes are parallel); ``yaw_deg``: the direction from hole 0
    to hole 1 about the vertical; ``wrist_flipped``: the posture the operator
    uses for it.
    """

    holes_mm: NDArray[np.float64]
    axis: NDArray[np.float64]
    yaw_deg: float
    height_mm: float
    wrist_flipped: bool

    def to_json(self) -> dict[str, Any]:
        """A plain description for a session header's ``meta``."""
        return {
            "holes_mm": self.holes_mm.tolist(),
            "axis": self.axis.tolist(),
            "yaw_deg": self.yaw_deg,
            "height_mm": self.height_mm,
            "wrist_flipped": self.wrist_flipped,
        }


# ------------------------------------------------------------------------ the plan
@dataclass(frozen=True)
class Articulation:
    """One posture of the articulation test: which way the stylus points, the wrist.

    ``gamma_deg`` holds the joint angles of the planning model for it (the
    emulated operator moves there; a technician reads :meth:`describe`).
    """

    axis: tuple[float, float, float]
    wrist_flipped: bool
    gamma_deg: tuple[float, ...]

    @property
    def tilt_deg(self) -> float:
        """The stylus's angle off pointing straight down."""
        return math.degrees(math.acos(max(-1.0, min(1.0, -self.axis[2]))))

    @property
    def toward_deg(self) -> float:
        """The bearing (base frame, from the x axis) the stylus's top leans toward."""
        return math.degrees(math.atan2(-self.axis[1], -self.axis[0])) % 360.0

    def describe(self) -> str:
        wrist = "wrist turned over" if self.wrist_flipped else "wrist normal"
        if self.tilt_deg < 1.0:
            return f"stylus vertical, {wrist}"
        return f"stylus tilted {self.tilt_deg:.0f}° leaning toward {self.toward_deg:.0f}°, {wrist}"

    def to_json(self) -> dict[str, Any]:
        return {
            "axis": list(self.axis),
            "wrist_flipped": self.wrist_flipped,
            "gamma_deg": list(self.gamma_deg),
        }

    @classmethod
    def from_json(cls, doc: Mapping[str, Any]) -> Articulation:
        axis = tuple(float(v) for v in doc["axis"])
        gamma = tuple(float(v) for v in doc["gamma_deg"])
        if len(axis) != 3 or len(gamma) != N_JOINTS or not isinstance(doc["wrist_flipped"], bool):
            raise ValueError("articulation: axis 3 numbers, gamma_deg 5, wrist_flipped a bool")
        return cls(axis, doc["wrist_flipped"], gamma)


@dataclass(frozen=True)
class SpatPlace:
    """Where the conical seat goes for the articulation test, and the articulations there."""

    point_mm: tuple[float, float, float]
    articulations: tuple[Articulation, ...]

    def describe(self, *, plate_mm: float) -> str:
        x, y, z = self.point_mm
        bearing = math.degrees(math.atan2(y, x))
        side = "left" if bearing > 0 else "right"
        on = (
            "on the plate" if abs(z - plate_mm) < 1e-6 else f"{z - plate_mm:.0f} mm above the plate"
        )
        return (
            f"{on}, {math.hypot(x, y):.0f} mm from the base axis, "
            f"{abs(bearing):.0f}° {side} of straight ahead"
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "point_mm": list(self.point_mm),
            "articulations": [a.to_json() for a in self.articulations],
        }

    @classmethod
    def from_json(cls, doc: Mapping[str, Any]) -> SpatPlace:
        point = tuple(float(v) for v in doc["point_mm"])
        if len(point) != 3:
            raise ValueError("spat place: point_mm must be 3 numbers")
        return cls(point, tuple(Articulation.from_json(a) for a in doc["articulations"]))


def placement_from_json(doc: dict[str, Any]) -> Placement:
    """The inverse of :meth:`Placement.to_json`; raises ``ValueError`` naming the field."""
    try:
        holes = np.array(doc["holes_mm"], dtype=np.float64)
        axis = np.array(doc["axis"], dtype=np.float64)
        yaw, height, flipped = float(doc["yaw_deg"]), float(doc["height_mm"]), doc["wrist_flipped"]
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"placement {doc!r}: missing or malformed field ({exc})") from None
    if holes.shape != (2, 3) or axis.shape != (3,) or not isinstance(flipped, bool):
        raise ValueError("placement: holes_mm must be 2×3, axis 3 numbers, wrist_flipped a bool")
    holes.setflags(write=False)
    axis.setflags(write=False)
    return Placement(holes, axis, yaw, height, flipped)


def describe_placement(placement: Placement, *, plate_mm: float) -> str:
    """Where the technician puts the cuboid, in words: distance and bearing from the base axis."""
    centre = placement.holes_mm.mean(axis=0)
    radius = float(np.hypot(centre[0], centre[1]))
    bearing = float(np.degrees(np.arctan2(centre[1], centre[0])))
    side = "left" if bearing > 0 else "right"
    on = (
        "on the plate"
        if abs(placement.height_mm - plate_mm) < 1e-6
        else f"on the {placement.height_mm - plate_mm:.0f} mm spacer block"
    )
    wrist = "wrist turned over" if placement.wrist_flipped else "wrist normal"
    return (
        f"{on}, centre {radius:.0f} mm from the base axis, {abs(bearing):.0f}° {side} of "
        f"straight ahead, hole 0 → hole 1 pointing {placement.yaw_deg % 360:.0f}°; {wrist}"
    )
