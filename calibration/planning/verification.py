"""The plan of a verification run: length-test placements and articulation-test places."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from idcmm.calibration.fixture import (
    PAPER_HOLE_DISTANCE_MM,
    Placement,
    SpatPlace,
    describe_placement,
    placement_from_json,
)
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.planning.articulations import (
    _PLACE_ATTEMPTS,
    SPAT_TILT_DEG,
    plan_articulations,
)
from idcmm.calibration.planning.placements import plan_placements

PLAN_FORMAT = "idcmm-verify-plan/1"


#: Plate heights for the length test (mm above the base frame): plate and spacer blocks.
LENGTH_HEIGHTS_MM: tuple[float, ...] = (30.0, 80.0, 140.0)


#: Distance bands from the base axis (mm); the last one reaches out to near the reach limit.
REACH_BANDS_MM: tuple[tuple[float, float], ...] = ((220.0, 300.0), (300.0, 380.0), (380.0, 450.0))


#: Places of the articulation test: (distance from the base axis mm, bearing deg, height mm).
#: Bearings keep clear of straight ahead, where joint 1's reading wraps.
SPAT_PLACES: tuple[tuple[float, float, float], ...] = (
    (280.0, 30.0, 30.0),
    (360.0, -35.0, 80.0),
    (420.0, 25.0, 30.0),
    (300.0, -25.0, 140.0),
    (380.0, 45.0, 80.0),
)


@dataclass(frozen=True)
class VerificationPlan:
    """The locations of one verification run, in the order they are prompted."""

    length: tuple[Placement, ...]
    spat: tuple[SpatPlace, ...]
    hole_distance_mm: float
    seed: int
    heights_mm: tuple[float, ...] = LENGTH_HEIGHTS_MM

    @property
    def plate_mm(self) -> float:
        return min(self.heights_mm)

    def to_json(self) -> dict[str, Any]:
        return {
            "format": PLAN_FORMAT,
            "seed": self.seed,
            "hole_distance_mm": self.hole_distance_mm,
            "heights_mm": list(self.heights_mm),
            "length": [p.to_json() for p in self.length],
            "spat": [s.to_json() for s in self.spat],
        }

    @classmethod
    def from_json(cls, doc: Mapping[str, Any]) -> VerificationPlan:
        """Rebuild a plan stored in a session header; ``ValueError`` names what is wrong."""
        if not isinstance(doc, Mapping) or doc.get("format") != PLAN_FORMAT:
            raise ValueError(f"verification plan: expected format {PLAN_FORMAT!r}")
        try:
            return cls(
                tuple(placement_from_json(p) for p in doc["length"]),
                tuple(SpatPlace.from_json(s) for s in doc["spat"]),
                float(doc["hole_distance_mm"]),
                int(doc["seed"]),
                tuple(float(h) for h in doc["heights_mm"]),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"verification plan: missing or malformed field ({exc})") from None


def plan_length(
    n: int,
    rng: np.random.Generator,
    model: KinematicModel,
    *,
    hole_distance_mm: float = PAPER_HOLE_DISTANCE_MM,
    heights_mm: Sequence[float] = LENGTH_HEIGHTS_MM,
    bands_mm: Sequence[tuple[float, float]] = REACH_BANDS_MM,
) -> list[Placement]:
    """``n`` cuboid placements cycling through every (height, reach band) cell.

    Location ``j`` goes to cell ``j mod cells`` (heights vary fastest), at a
    random position and yaw inside it, the wrist turned over for odd ``j``
    (or, where that posture finds no placement, the other); every placement
    is reachable by ``model`` in its posture.
    """
    cells = [(h, b) for b in bands_mm for h in heights_mm]
    out = []
    for j in range(n):
        h, band = cells[j % len(cells)]
        flip = bool(j % 2)
        # Out at the reach limit few poses keep both holes clear of every reading's
        # wrap; a cell that gives none in one posture is tried again, then in the other.
        for attempt, posture in enumerate((flip, flip, not flip)):
            try:
                placed = plan_placements(
                    1,
                    rng,
                    heights_mm=(h,),
                    wrist_flip=posture,
                    hole_distance_mm=hole_distance_mm,
                    true_model=model,
                    radius_mm=band,
                )
            except ValueError:
                if attempt == 2:
                    raise
                continue
            out.extend(placed)
            break
    return out


def plan_verification(
    model: KinematicModel,
    *,
    seed: int = 0,
    locations: int = 15,
    places: int = 5,
    articulations: int = 5,
    hole_distance_mm: float = PAPER_HOLE_DISTANCE_MM,
    heights_mm: Sequence[float] = LENGTH_HEIGHTS_MM,
    max_tilt_deg: float = SPAT_TILT_DEG,
) -> VerificationPlan:
    """The whole run: ``locations`` length locations, ``places`` × ``articulations`` SPAT poses.

    SPAT places cycle through :data:`SPAT_PLACES` (jittered by a few mm from
    ``seed``); ``places`` or ``locations`` may be 0 to plan one test only.
    """
    if locations < 0 or places < 0:
        raise ValueError("`locations` and `places` must be non-negative")
    rng = np.random.default_rng(seed)
    length = plan_length(
        locations, rng, model, hole_distance_mm=hole_distance_mm, heights_mm=heights_mm
    )
    spat = []
    for k in range(places):
        r0, bearing, h = SPAT_PLACES[k % len(SPAT_PLACES)]
        for attempt in range(_PLACE_ATTEMPTS):
            # A place where too few articulations keep clear of the wraps moves a little.
            r = r0 + rng.uniform(-10.0, 10.0) * (1 + attempt)
            b = math.radians(bearing + rng.uniform(-5.0, 5.0) * (1 + attempt))
            point = (r * math.cos(b), r * math.sin(b), h)
            try:
                arts = plan_articulations(
                    point, articulations, rng, model, max_tilt_deg=max_tilt_deg
                )
            except ValueError:
                if attempt == _PLACE_ATTEMPTS - 1:
                    raise
                continue
            spat.append(SpatPlace(point, arts))
            break
    return VerificationPlan(
        tuple(length), tuple(spat), float(hole_distance_mm), int(seed), tuple(heights_mm)
    )


def describe_length_location(plan: VerificationPlan, j: int) -> str:
    """Where the technician puts the cuboid for length location ``j``."""
    return describe_placement(plan.length[j], plate_mm=plan.plate_mm)
