"""Where the two-hole cuboid goes: random planar placements that the arm can reach.

Each placement keeps every reading :data:`WRAP_MARGIN_DEG` from its wrap and
both holes within :data:`RADIUS_RANGE_MM` and :data:`AZIMUTH_RANGE_DEG`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from idcmm.calibration.fixture import DOWN, PAPER_HOLE_DISTANCE_MM, Placement
from idcmm.calibration.ik import (
    readings_from_gamma,
    solve_branch,
    within_reach,
    wrap_clearance,
)
from idcmm.calibration.model import N_JOINTS, KinematicModel
from idcmm.calibration.presets import load_preset

#: Where the fixture's holes may lie: distance from the base axis (mm) …
RADIUS_RANGE_MM = (220.0, 400.0)


#: … and direction around it (deg from the base frame's x axis).
AZIMUTH_RANGE_DEG = (-60.0, 60.0)


#: Planned poses keep every noise-free reading this far from its wrap at 0/360 (deg).
WRAP_MARGIN_DEG = 0.25


def _flip_plan(n: int, wrist_flip: bool | Literal["alternate"]) -> NDArray[np.bool_]:
    if wrist_flip == "alternate":
        return np.arange(n) % 2 == 1
    if isinstance(wrist_flip, bool | np.bool_):
        return np.full(n, bool(wrist_flip))
    raise ValueError(f"`wrist_flip` must be True, False or 'alternate', got {wrist_flip!r}")


def _half_span(yaw_deg: NDArray[np.float64], hole_distance_mm: float) -> NDArray[np.float64]:
    """Vectors (N, 3) from the cuboid's centre to hole 1 (hole 0 lies opposite)."""
    y = np.deg2rad(yaw_deg)
    return 0.5 * hole_distance_mm * np.stack((np.cos(y), np.sin(y), np.zeros_like(y)), axis=1)


def plan_placements(
    n: int,
    rng: np.random.Generator,
    *,
    heights_mm: Sequence[float] = (30.0,),
    wrist_flip: bool | Literal["alternate"] = False,
    hole_distance_mm: float = PAPER_HOLE_DISTANCE_MM,
    true_model: KinematicModel | None = None,
    radius_mm: tuple[float, float] = RADIUS_RANGE_MM,
    azimuth_deg: tuple[float, float] = AZIMUTH_RANGE_DEG,
) -> list[Placement]:
    """``n`` random placements of the cuboid, each reachable in its wrist posture.

    The cuboid's centre is uniform over the plate's annular sector (shrunk by
    half the hole distance, so both holes lie inside), its yaw uniform over a
    full turn; placement ``i`` sits on plate ``heights_mm[i % len]`` and uses
    the flipped wrist if ``wrist_flip`` is True, or for odd ``i`` if it is
    ``"alternate"``. Candidates that the true arm cannot reach in that posture,
    or only with a reading near a wrap or with the two holes across one, are
    drawn again.
    """
    if n < 0:
        raise ValueError(f"`n` must be non-negative, got {n}")
    heights = [float(h) for h in heights_mm]
    if not heights:
        raise ValueError("`heights_mm` must name at least one plate height")
    if hole_distance_mm <= 0:
        raise ValueError(f"`hole_distance_mm` must be positive, got {hole_distance_mm}")
    r_lo, r_hi = radius_mm[0] + hole_distance_mm / 2, radius_mm[1] - hole_distance_mm / 2
    if not 0 <= r_lo < r_hi:
        raise ValueError(f"`radius_mm` {radius_mm} leaves no room for the cuboid")
    model = true_model if true_model is not None else load_preset("paper-true")
    flips = _flip_plan(n, wrist_flip)
    height = np.array([heights[i % len(heights)] for i in range(n)])
    centres = np.zeros((n, 3))
    yaw = np.zeros(n)
    todo = np.arange(n)
    barren = 0  # rounds in a row that placed nothing: the region is out of reach
    for _ in range(50):
        if todo.size == 0:
            break
        m = todo.size
        r = np.sqrt(rng.uniform(r_lo**2, r_hi**2, m))  # uniform over the area
        az = np.deg2rad(rng.uniform(*azimuth_deg, m))
        yw = rng.uniform(0.0, 360.0, m)
        c = np.stack((r * np.cos(az), r * np.sin(az), height[todo]), axis=1)
        half = _half_span(yw, hole_distance_mm)
        points = np.concatenate((c - half, c + half))
        fl = np.concatenate((flips[todo], flips[todo]))
        axes = np.broadcast_to(DOWN, points.shape)
        ok = within_reach(model, points, axes)
        ok[:m] &= ok[m:]
        ok[m:] = ok[:m]
        gamma = np.zeros((2 * m, N_JOINTS))
        if ok.any():
            tried = np.nonzero(ok)[0]
            g, solved, _ = solve_branch(model, points[tried], axes[tried], fl[tried])
            gamma[tried] = g
            ok[tried] = solved
        ok &= wrap_clearance(model, gamma) > WRAP_MARGIN_DEG
        # Both holes on one side of every reading's wrap: a pair that straddles
        # it would differ by 360·(f − 1) in γ, not by the fixture.
        theta = np.full(gamma.shape, np.nan)
        theta[ok] = readings_from_gamma(model, gamma[ok])
        good = ok[:m] & ok[m:] & np.all(np.abs(theta[:m] - theta[m:]) < 180.0, axis=1)
        centres[todo[good]] = c[good]
        yaw[todo[good]] = yw[good]
        todo = todo[~good]
        barren = 0 if good.any() else barren + 1
        if barren >= 5:
            break
    if todo.size:
        raise ValueError(
            f"could not place the cuboid reachably for placements {todo.tolist()[:10]}: "
            "check `radius_mm`, `azimuth_deg` and `heights_mm` against the arm"
        )
    half = _half_span(yaw, hole_distance_mm)
    out = []
    for i in range(n):
        holes = np.stack((centres[i] - half[i], centres[i] + half[i]))
        holes.setflags(write=False)
        axis = DOWN.copy()
        axis.setflags(write=False)
        out.append(Placement(holes, axis, float(yaw[i]), float(height[i]), bool(flips[i])))
    return out
