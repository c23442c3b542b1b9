"""Where to put the fixture next, and how identifiable the arm is so far.

A pair of insertions tells the solver only what the arm's model predicts
*differently* from one pose to the next, so where the cuboid goes decides
which parameters can be learned: on one plate with one wrist posture far
fewer are (the paper's simulation notes). The plan therefore draws a pool of
reachable candidate placements over the plate, over orientations, over two
heights (the plate and a spacer block) and with the wrist turned over for
every other one (:func:`idcmm.calibration.simulate.plan_placements`), predicts
each candidate's readings with the *nominal* model (the only one known before
calibrating), and picks training locations greedily: each next one is the
candidate that adds the most information, i.e. maximises
``log det(JᵀJ + λI)`` over the identifiable parameters (D-optimal design,
one rank-5 update per candidate, all candidates at once). Validation
locations are drawn at random from the rest of the pool: held-out data must
look like the arm's ordinary use, not like the best-conditioned poses.

Identifiability follows :mod:`.identify`: columns scaled by
:data:`~.identify.PARAMETER_SCALES`, D held at the fixture's certified value,
and the parameters the pooled Jacobian cannot see (rigid motion of the base
and the stylus-offset duplicates) left out. :func:`condition_number` is what
the guided flow shows as locations accumulate: infinite until the recorded
pairs pin down every identifiable parameter, then falling.

The cone-seat step (:func:`plan_cone_seats`) plans where the conical seat
goes after the hole pairs, and the articulations at each place: the hole
pairs never tilt the stylus, the articulations do, and a place is worth what
its articulations tell about the arm beyond a shift of the seat.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .articulation import ArticulationCost
from .cost import N_TERMS, FixtureCost
from .identify import PARAMETER_SCALES, analyse
from .ik import readings_from_gamma
from .model import INDEX_D, N_PARAMETERS, PARAMETER_NAMES, KinematicModel
from .simulate import Placement, VirtualArm, plan_placements

if TYPE_CHECKING:  # verify imports this module; the planner imports it at call time
    from .verify import SpatPlace

#: Plate height above the arm's base (mm) and the spacer block's top.
DEFAULT_HEIGHTS_MM: tuple[float, float] = (30.0, 80.0)
#: Candidates drawn per plan; the greedy choice looks at all of them.
DEFAULT_POOL = 240
#: Ridge added to JᵀJ so that the first picks (rank-deficient) still compare.
_RIDGE = 1e-6


@dataclass(frozen=True)
class PlannedLocation:
    """One location of the plan: its index in the session, where the cuboid goes, its role."""

    location: int
    placement: Placement
    validation: bool

    def to_json(self) -> dict[str, Any]:
        return {
            "location": self.location,
            "validation": self.validation,
            **self.placement.to_json(),
        }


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


@dataclass(frozen=True)
class Plan:
    """The locations of one guided session, in the order they are prompted."""

    locations: tuple[PlannedLocation, ...]
    identifiable: tuple[str, ...]
    #: Directions the fixture barely sees (named combinations), left out of ``identifiable``.
    weak: tuple[str, ...]
    #: Predicted condition number after each training location (nominal readings).
    predicted_condition: tuple[float, ...]
    seed: int
    heights_mm: tuple[float, ...]

    @property
    def training(self) -> list[PlannedLocation]:
        return [p for p in self.locations if not p.validation]

    @property
    def validation(self) -> list[PlannedLocation]:
        return [p for p in self.locations if p.validation]

    def by_location(self, location: int) -> PlannedLocation:
        for p in self.locations:
            if p.location == location:
                return p
        raise KeyError(f"location {location} is not in the plan")

    def to_json(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "heights_mm": list(self.heights_mm),
            "identifiable": list(self.identifiable),
            "weak": list(self.weak),
            "predicted_condition": [_finite_or_none(c) for c in self.predicted_condition],
            "locations": [p.to_json() for p in self.locations],
        }

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> Plan:
        """Rebuild a plan stored in a session header; ``ValueError`` names what is wrong."""
        try:
            locs = tuple(
                PlannedLocation(int(d["location"]), placement_from_json(d), bool(d["validation"]))
                for d in doc["locations"]
            )
            ident = tuple(str(n) for n in doc["identifiable"])
            weak = tuple(str(n) for n in doc.get("weak", ()))
            cond = tuple(
                float("inf") if c is None else float(c) for c in doc["predicted_condition"]
            )
            seed, heights = int(doc["seed"]), tuple(float(h) for h in doc["heights_mm"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"plan: missing or malformed field ({exc})") from None
        unknown = [n for n in ident if n not in PARAMETER_NAMES]
        if unknown:
            raise ValueError(f"plan.identifiable: unknown parameters {unknown}")
        return cls(locs, ident, weak, cond, seed, heights)


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def location_jacobians(model: KinematicModel, q0: ArrayLike, q1: ArrayLike) -> NDArray[np.float64]:
    """Residual Jacobian blocks (M, 5, 29) of each location's pair at ``model``'s parameters."""
    a0 = np.asarray(q0, dtype=np.float64).reshape(-1, 5)
    a1 = np.asarray(q1, dtype=np.float64).reshape(-1, 5)
    if a0.shape[0] == 0:
        return np.zeros((0, N_TERMS, N_PARAMETERS))
    cost = FixtureCost.build(a0, a1, beta_deg=model.beta_deg)
    jac = cost.jacobian(model.to_vector())
    return jac.reshape(a0.shape[0], N_TERMS, N_PARAMETERS)


def identifiable_parameters(blocks: NDArray[np.float64]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(well identified parameters, weak directions) of a rich set of locations, D held fixed.

    Left out: what no fixture location can see (rigid motion of the base, the
    stylus offsets that duplicate joint 5's), and the leading parameter of each
    direction that is barely seen (on this arm joints 2 and 3 are nearly
    parallel, so only ``d2 + d3`` is well determined). A condition number
    over what remains is one the operator can watch fall.
    """
    free = [i for i in range(N_PARAMETERS) if i != INDEX_D]
    result = analyse(blocks.reshape(-1, N_PARAMETERS), free)
    lead = {max(d.coefficients, key=lambda k: abs(d.coefficients[k])) for d in result.weak}
    kept = tuple(n for n in result.free if n not in result.to_fix and n not in lead)
    return kept, tuple(d.name for d in result.weak)


def _columns(names: Sequence[str]) -> NDArray[np.int64]:
    return np.array([PARAMETER_NAMES.index(n) for n in names], dtype=np.int64)


def _scaled(blocks: NDArray[np.float64], names: Sequence[str]) -> NDArray[np.float64]:
    idx = _columns(names)
    return blocks[..., idx] * PARAMETER_SCALES[idx]


def condition_number(blocks: NDArray[np.float64], identifiable: Sequence[str]) -> float:
    """Condition number of the scaled Jacobian of these locations over ``identifiable``.

    Infinite while the locations cannot yet tell every identifiable parameter
    apart (too few of them, or too alike).
    """
    j = _scaled(np.asarray(blocks), identifiable).reshape(-1, len(identifiable))
    if j.shape[0] < j.shape[1]:
        return float("inf")
    s = np.linalg.svd(j, compute_uv=False)
    if s[-1] <= s[0] * 1e-12:
        return float("inf")
    return float(s[0] / s[-1])


def greedy_order(
    blocks: NDArray[np.float64],
    identifiable: Sequence[str],
    count: int,
    *,
    start: NDArray[np.float64] | None = None,
) -> list[int]:
    """Indices of ``count`` candidates, each the one adding most ``log det`` of the information.

    ``blocks`` (N, 5, 29) are the candidates' Jacobian blocks; ``start``
    (k, 5, 29), if given, are locations already measured.
    """
    j = _scaled(blocks, identifiable)  # (N, 5, p)
    p = j.shape[2]
    if count > j.shape[0]:
        raise ValueError(f"`count` {count} exceeds the {j.shape[0]} candidates")
    info = np.zeros((p, p))
    if start is not None and len(start):
        s = _scaled(start, identifiable).reshape(-1, p)
        info += s.T @ s
    ridge = _RIDGE * max(float(np.einsum("nij,nij->", j, j)) / (j.shape[0] * p), 1e-300)
    info += ridge * np.eye(p)
    chosen: list[int] = []
    available = np.ones(j.shape[0], dtype=bool)
    eye = np.eye(N_TERMS)
    for _ in range(count):
        inv = np.linalg.inv(info)
        # det(A + JᵀJ) / det(A) = det(I + J A⁻¹ Jᵀ) for each candidate at once
        m = eye + np.einsum("nip,pq,njq->nij", j, inv, j)
        _, gain = np.linalg.slogdet(m)
        gain[~available] = -np.inf
        best = int(np.argmax(gain))
        chosen.append(best)
        available[best] = False
        info += j[best].T @ j[best]
    return chosen


def make_plan(
    nominal: KinematicModel,
    *,
    locations: int,
    validation: int,
    seed: int,
    heights_mm: Sequence[float] = DEFAULT_HEIGHTS_MM,
    hole_distance_mm: float | None = None,
    pool: int = DEFAULT_POOL,
) -> Plan:
    """The session's locations: ``locations`` chosen for conditioning, ``validation`` at random.

    Same arguments ⇒ same plan (the pool comes from ``default_rng(seed)``), so
    a resumed or repeated emulated session prompts the same placements.
    """
    if locations < 1 or validation < 0:
        raise ValueError("`locations` must be at least 1 and `validation` non-negative")
    total = locations + validation
    rng = np.random.default_rng(seed)
    d = nominal.hole_distance_mm if hole_distance_mm is None else hole_distance_mm
    candidates = plan_placements(
        max(pool, 2 * total),
        rng,
        heights_mm=tuple(heights_mm),
        wrist_flip="alternate",
        hole_distance_mm=d,
        true_model=nominal,
    )
    q0, q1 = VirtualArm(nominal, noise_deg=0.0).insert(candidates, noise=False)
    blocks = location_jacobians(nominal, q0, q1)
    ident, weak = identifiable_parameters(blocks)
    order = greedy_order(blocks, ident, locations)
    predicted = tuple(condition_number(blocks[order[: k + 1]], ident) for k in range(len(order)))
    rest = np.setdiff1d(np.arange(len(candidates)), order)
    held = rng.choice(rest, size=validation, replace=False) if validation else []
    planned = [PlannedLocation(k, candidates[i], False) for k, i in enumerate(order)]
    planned += [
        PlannedLocation(locations + k, candidates[int(i)], True) for k, i in enumerate(held)
    ]
    return Plan(
        tuple(planned), ident, weak, predicted, int(seed), tuple(float(h) for h in heights_mm)
    )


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
    cols = _columns(names or [n for n in PARAMETER_NAMES if n not in _NOT_ARM])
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
    Returns :class:`idcmm.calibration.verify.SpatPlace` objects: ``point_mm``,
    ``articulations`` (each with ``describe()``), ``describe(plate_mm=...)``.
    Same arguments ⇒ same plan. Raises ``ValueError`` when a height has no
    reachable site.
    """
    from .verify import SpatPlace, plan_articulations

    if places < 1 or articulations < 2 or candidates < 1:
        raise ValueError(
            "`places` must be at least 1, `articulations` at least 2, `candidates` at least 1"
        )
    heights = [float(h) for h in heights_mm]
    if not heights:
        raise ValueError("`heights_mm` must name at least one height")
    rng = np.random.default_rng(seed)
    names = [n for n in PARAMETER_NAMES if n not in _NOT_ARM]
    info = _RIDGE * np.eye(len(names))
    typical = hole_placements
    if typical is None and hole_pairs:
        typical = plan_placements(
            hole_pairs, rng, heights_mm=heights, wrist_flip="alternate", true_model=model
        )
    if typical:
        q0, q1 = VirtualArm(model, noise_deg=0.0).insert(typical, noise=False)
        j = _scaled(location_jacobians(model, q0, q1), names).reshape(-1, len(names))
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
