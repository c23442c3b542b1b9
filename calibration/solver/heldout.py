"""What a calibration is judged on: records it never trained on, nominal against calibrated.

Hole pairs give the paper's Fig. 6 figures (:func:`validation_errors`);
cone-seat places the single-point articulation test's (:func:`articulation_spread`).
:func:`held_out` gathers a session's own held-out records (``holdout``
locations drawn with the seed, its validation locations, the places its
header lists as ``meta.held_out_places``) and those of a second session.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from idcmm.calibration.model import KinematicModel
from idcmm.calibration.session import Session
from idcmm.calibration.solver.cost import hole_distance_errors
from idcmm.calibration.verify import spat_test


def validation_errors(
    x: NDArray[np.float64],
    q0: NDArray[np.float64],
    q1: NDArray[np.float64],
    hole_distance_mm: float,
    beta_deg: Sequence[float],
) -> dict[str, Any]:
    """Fig. 6's figures: mean, sd and max of |D − |p⁰ − p¹|| (mm), and parallelism (deg)."""
    dist, angle = hole_distance_errors(x, q0, q1, hole_distance_mm, beta_deg)
    return {
        "n": int(dist.size),
        "mean_mm": float(dist.mean()),
        "sd_mm": float(dist.std(ddof=1)) if dist.size > 1 else 0.0,
        "max_mm": float(dist.max()),
        "parallelism_mean_deg": float(angle.mean()),
        "parallelism_max_deg": float(angle.max()),
        "per_location_mm": dist.tolist(),
    }


def articulation_spread(
    x: NDArray[np.float64], readings: Mapping[int, ArrayLike], beta_deg: Sequence[float]
) -> dict[str, Any]:
    """The single-point articulation test's figures of the model ``x`` on these places.

    ``max_mm``: the largest tip deviation from its place's mean; ``two_sigma_mm``:
    2σ pooled over the places (as ``idcmmd verify``); per place the largest.
    """
    model = KinematicModel.from_vector(x, beta_deg=beta_deg)
    res = spat_test(model, readings)
    return {
        "places": len(res.places),
        "articulations": res.n,
        "max_mm": res.max_mm,
        "two_sigma_mm": res.two_sigma_mm,
        "per_place_max_mm": [p.max_mm for p in res.places],
    }


def brief(v: dict[str, Any] | None) -> dict[str, Any] | None:
    """Figures without their per-record lists (for summaries and provenance)."""
    if v is None:
        return None
    return {k: val for k, val in v.items() if k not in ("per_location_mm", "per_place_max_mm")}


def usable_places(
    session: Session, warnings: list[str]
) -> dict[int, tuple[list[int], NDArray[np.float64]]]:
    """Cone-seat places with at least 2 articulations (ids, readings); the others are named."""
    out = {}
    for place, (arts, q) in session.spat_readings().items():
        if q.shape[0] >= 2:
            out[place] = (arts, q)
        else:
            warnings.append(
                f"{session.path}: cone-seat place {place} has only {q.shape[0]} articulation; "
                "left out (a place needs at least 2)"
            )
    return out


@dataclass
class HeldOut:
    """Records no fit trains on: hole pairs (with where each came from) and cone-seat places."""

    q0: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 5)))
    q1: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 5)))
    locations: list[tuple[str, int]] = field(default_factory=list)
    places: dict[int, NDArray[np.float64]] = field(default_factory=dict)

    def add_pairs(self, session: Session, locations: Sequence[int]) -> None:
        if not locations:
            return
        a, b, ids = session.pairs(locations)
        self.q0, self.q1 = np.vstack((self.q0, a)), np.vstack((self.q1, b))
        self.locations += [(session.path, int(i)) for i in ids]

    def figures(
        self, x: NDArray[np.float64], d_mm: float, beta_deg: Sequence[float]
    ) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
        """Hole and articulation figures of the model ``x`` (``None`` where nothing is held out)."""
        holes = validation_errors(x, self.q0, self.q1, d_mm, beta_deg) if self.locations else None
        arts = articulation_spread(x, self.places, beta_deg) if self.places else None
        return holes, arts


def held_out(
    session: Session,
    validate: Session | None,
    drawn: Sequence[int],
    own_places: Mapping[int, NDArray[np.float64]],
    warnings: list[str],
) -> HeldOut:
    """The session's drawn and validation locations, its held-out places, and ``validate``'s."""
    out = HeldOut(places=dict(own_places))
    out.add_pairs(session, sorted(set(drawn) | set(session.complete_locations(validation=True))))
    if validate is not None:
        bad = validate.incomplete_locations()
        if bad:
            warnings.append(f"{validate.path}: incomplete location(s) {bad} left out")
        out.add_pairs(validate, validate.complete_locations())
        offset = max(out.places) + 1 if out.places else 0  # numbered after the session's own
        for p, (_, q) in usable_places(validate, warnings).items():
            out.places[p + offset] = q
    return out
