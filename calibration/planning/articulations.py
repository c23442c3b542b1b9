"""Where the cone seat goes and which articulations to take there.

The calibration's cone-seat places (:func:`plan_cone_seats`, chosen for what
they add to the hole pairs' information) and the articulation postures at one
place (:func:`plan_articulations`), shared by calibration and verification.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from idcmm.calibration.fixture import Articulation, Placement, SpatPlace
from idcmm.calibration.ik import branch_of, gamma_from_readings, readings_from_gamma
from idcmm.calibration.model import N_JOINTS, PARAMETER_NAMES, KinematicModel
from idcmm.calibration.planning.design import (
    DEFAULT_HEIGHTS_MM,
    RIDGE,
    location_jacobians,
    parameter_columns,
    scaled_blocks,
)
from idcmm.calibration.planning.placements import plan_placements
from idcmm.calibration.simulation.virtual_arm import VirtualArm
from idcmm.calibration.solver.articulation import ArticulationCost
from idcmm.calibration.solver.identify import PARAMETER_SCALES

#: How far the stylus tilts off the vertical in the articulation test (deg).
SPAT_TILT_DEG = 30.0


#: An articulation set keeps each joint's readings within this span (deg): under half a turn.
_SPAN_LIMIT_DEG = 170.0


#: Places tried (each further from the nominal place) before a SPAT plan gives up.
_PLACE_ATTEMPTS = 5


def _wrap_safe_subset(theta: NDArray[np.float64], n: int, flipped: NDArray[np.bool_]) -> list[int]:
    """``n`` row indices (or as many as fit) whose readings span under half a turn per joint.

    Greedy in row order, started from each row in turn (the first row kept
    decides which side of each wrap the set lies on). Of the full sets, the
    first with both wrist postures wins; otherwise the first full or largest.
    """
    best: list[int] = []
    rows = theta.shape[0]
    for start in range(rows):
        chosen: list[int] = []
        lo = np.full(N_JOINTS, np.inf)
        hi = np.full(N_JOINTS, -np.inf)
        for i in (*range(start, rows), *range(start)):
            new_lo, new_hi = np.minimum(lo, theta[i]), np.maximum(hi, theta[i])
            if np.all(new_hi - new_lo < _SPAN_LIMIT_DEG):
                chosen.append(i)
                lo, hi = new_lo, new_hi
                if len(chosen) == n:
                    break
        if len(chosen) == n and len(set(flipped[chosen].tolist())) == 2:
            return sorted(chosen)
        if len(chosen) > len(best):
            best = chosen
    return sorted(best)


def plan_articulations(
    point_mm: ArrayLike,
    n: int,
    rng: np.random.Generator,
    model: KinematicModel,
    *,
    max_tilt_deg: float = SPAT_TILT_DEG,
    min_tilt_deg: float = 0.0,
) -> tuple[Articulation, ...]:
    """``n`` articulations about one point, wrist normal and turned over, wrap-safe.

    Candidates come from :meth:`VirtualArm.articulations` (directions over a
    cone, alternate wrist postures), those tilted less than ``min_tilt_deg``
    left out; taken in a random order, each is kept if the set's readings
    still span under half a turn on every joint.
    """
    if n < 2:
        raise ValueError(f"an articulation test needs at least 2 articulations, got {n}")
    if not 0.0 <= min_tilt_deg < max_tilt_deg:
        raise ValueError(f"`min_tilt_deg` must lie in [0, {max_tilt_deg}), got {min_tilt_deg}")
    arm = VirtualArm(model, noise_deg=0.0)
    pool = 4 * n if min_tilt_deg == 0.0 else 6 * n  # the spiral's share above min_tilt
    theta = arm.articulations(point_mm, pool, max_tilt_deg=max_tilt_deg, noise=False)
    if min_tilt_deg > 0.0:
        _, z = model.tip_and_axis(theta)
        theta = theta[np.degrees(np.arccos(np.clip(-z[:, 2], -1.0, 1.0))) >= min_tilt_deg]
    order = rng.permutation(theta.shape[0])
    _, flipped_all = branch_of(gamma_from_readings(model, theta[order]))
    keep = [int(order[i]) for i in _wrap_safe_subset(theta[order], n, flipped_all)]
    if len(keep) < n:
        raise ValueError(
            f"only {len(keep)} of {n} articulations about "
            f"{np.round(np.asarray(point_mm, dtype=np.float64), 1).tolist()} mm "
            "keep every joint clear of its reading's wrap; choose another place"
        )
    gamma = gamma_from_readings(model, theta[keep])
    _, axes = model.tip_and_axis(theta[keep])
    _, flipped = branch_of(gamma)
    return tuple(
        Articulation(
            (float(a[0]), float(a[1]), float(a[2])),
            bool(f),
            tuple(float(g) for g in row),
        )
        for a, f, row in zip(axes, flipped, gamma, strict=True)
    )


#: The guided calibration's cone-seat step: places, articulations per place, largest tilt.
CONE_SEAT_PLACES = 4


CONE_SEAT_ARTICULATIONS = 8


CONE_SEAT_TILT_DEG = 30.0


#: The least tilt of a cone-seat articulation (deg): what a place tells about hz
#: grows with sin² of the tilt, so a nearly vertical stylus adds little.
CONE_SEAT_MIN_TILT_DEG = 15.0


#: Where a conical seat may go: (distance from the base axis mm, bearing deg), clear of
#: straight ahead (joint 1's reading wraps there) and of the reach limit.
CONE_SEAT_SITES: tuple[tuple[float, float], ...] = (
    (280.0, 30.0),
    (360.0, -35.0),
    (330.0, 45.0),
    (300.0, -25.0),
    (380.0, 25.0),
    (260.0, -45.0),
)


#: Unknowns that no articulation sees (rigid motion of the base) or that are the fixture's.
_NOT_ARM = ("d1", "e1", "D")


def articulation_information(
    model: KinematicModel, readings: ArrayLike, *, names: Sequence[str] | None = None
) -> NDArray[np.float64]:
    """Information (p, p) one place's articulations give about the arm, the seat's point removed.

    The tip Jacobians of the articulations (scaled by :data:`PARAMETER_SCALES`)
    minus their mean: a parameter change that moves every tip alike only moves
    the unknown point and tells nothing. ``names`` default to every unknown
    but ``d1``, ``e1`` and ``D``.
    """
    cols = parameter_columns(names or [n for n in PARAMETER_NAMES if n not in _NOT_ARM])
    cost = ArticulationCost.build({0: readings}, beta_deg=model.beta_deg)
    _, dp = cost.residuals_and_jacobian(model.to_vector(), np.zeros((1, 3)))
    j = dp[:, :, cols] * PARAMETER_SCALES[cols]
    j = (j - j.mean(axis=0)).reshape(-1, cols.size)
    return j.T @ j


def plan_cone_seats(
    model: KinematicModel,
    *,
    places: int = CONE_SEAT_PLACES,
    articulations: int = CONE_SEAT_ARTICULATIONS,
    seed: int = 0,
    heights_mm: Sequence[float] = DEFAULT_HEIGHTS_MM,
    max_tilt_deg: float = CONE_SEAT_TILT_DEG,
    min_tilt_deg: float = CONE_SEAT_MIN_TILT_DEG,
    candidates: int = 3,
    hole_pairs: int = 24,
    hole_placements: Sequence[Placement] | None = None,
) -> tuple[SpatPlace, ...]:
    """The cone-seat places of a calibration and the ``articulations`` at each, in prompt order.

    ``model`` is the arm as known before calibrating (the nominal; the true
    arm when emulating, whose joint angles the virtual operator needs).
    Places take the heights in turn (the plate, then the spacer block, …) so
    both are seen; for each, ``candidates`` sites of :data:`CONE_SEAT_SITES`
    (jittered from ``seed``) are planned and the one adding most ``log det``
    of the articulation information (:func:`articulation_information`) is
    kept. Each place's articulations tilt the stylus ``min_tilt_deg`` to
    ``max_tilt_deg`` in several directions, both wrist postures, every joint clear of its
    reading's wrap (:func:`idcmm.calibration.verify.plan_articulations`).
    The information starts from the session's hole pairs (``hole_placements``,
    e.g. ``plan.training`` placements of :func:`make_plan`) or, without them,
    from ``hole_pairs`` typical placements on the same heights (the wrist
    turned over every other time): a place is worth what it adds to what the
    hole pairs already tell, chiefly ``hz`` and how the tip offset trades
    against the wrist's offsets.
    Returns :class:`idcmm.calibration.fixture.SpatPlace` objects: ``point_mm``,
    ``articulations`` (each with ``describe()``), ``describe(plate_mm=...)``.
    Same arguments ⇒ same plan. Raises ``ValueError`` when a height has no
    reachable site.
    """
    from idcmm.calibration.fixture import SpatPlace
    from idcmm.calibration.planning.articulations import plan_articulations

    if places < 1 or articulations < 2 or candidates < 1:
        raise ValueError(
            "`places` must be at least 1, `articulations` at least 2, `candidates` at least 1"
        )
    heights = [float(h) for h in heights_mm]
    if not heights:
        raise ValueError("`heights_mm` must name at least one height")
    rng = np.random.default_rng(seed)
    names = [n for n in PARAMETER_NAMES if n not in _NOT_ARM]
    info = RIDGE * np.eye(len(names))
    typical = hole_placements
    if typical is None and hole_pairs:
        typical = plan_placements(
            hole_pairs, rng, heights_mm=heights, wrist_flip="alternate", true_model=model
        )
    if typical:
        q0, q1 = VirtualArm(model, noise_deg=0.0).insert(typical, noise=False)
        j = scaled_blocks(location_jacobians(model, q0, q1), names).reshape(-1, len(names))
        info = info + j.T @ j
    chosen: list[SpatPlace] = []
    site = 0
    for k in range(places):
        height = heights[k % len(heights)]
        best: tuple[float, SpatPlace, NDArray[np.float64]] | None = None
        tried = 0
        while tried < candidates and site < (places + 2) * len(CONE_SEAT_SITES):
            radius, bearing = CONE_SEAT_SITES[site % len(CONE_SEAT_SITES)]
            site += 1
            r = radius + rng.uniform(-10.0, 10.0)
            b = math.radians(bearing + rng.uniform(-5.0, 5.0))
            point = (r * math.cos(b), r * math.sin(b), height)
            try:
                arts = plan_articulations(
                    point,
                    articulations,
                    rng,
                    model,
                    max_tilt_deg=max_tilt_deg,
                    min_tilt_deg=min_tilt_deg,
                )
            except ValueError:
                continue
            tried += 1
            theta = readings_from_gamma(model, np.array([a.gamma_deg for a in arts]))
            gain = articulation_information(model, theta, names=names)
            score = float(np.linalg.slogdet(info + gain)[1])
            if best is None or score > best[0]:
                best = (score, SpatPlace(point, arts), gain)
        if best is None:
            raise ValueError(
                f"no reachable cone-seat place at height {height} mm: check `heights_mm`"
            )
        chosen.append(best[1])
        info = info + best[2]
    return tuple(chosen)
