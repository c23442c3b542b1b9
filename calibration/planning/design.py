"""Where to put the fixture next, and how identifiable the arm is so far.

A pair of insertions tells the solver only what the arm's model predicts
*differently* from one pose to the next, so where the cuboid goes decides
which parameters can be learned: on one plate with one wrist posture far
fewer are (the paper's simulation notes). The plan therefore draws a pool of
reachable candidate placements over the plate, over orientations, over two
heights (the plate and a spacer block) and with the wrist turned over for
every other one (:func:`idcmm.calibration.simulation.experiment.plan_placements`), predicts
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

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from idcmm.calibration.fixture import Placement, placement_from_json
from idcmm.calibration.model import INDEX_D, N_PARAMETERS, PARAMETER_NAMES, KinematicModel
from idcmm.calibration.planning.placements import plan_placements
from idcmm.calibration.simulation.virtual_arm import VirtualArm
from idcmm.calibration.solver.cost import N_TERMS, FixtureCost
from idcmm.calibration.solver.identify import PARAMETER_SCALES, analyse

if TYPE_CHECKING:  # verify imports this module; the planner imports it at call time
    pass

#: Plate height above the arm's base (mm) and the spacer block's top.
DEFAULT_HEIGHTS_MM: tuple[float, float] = (30.0, 80.0)
#: Candidates drawn per plan; the greedy choice looks at all of them.
DEFAULT_POOL = 240
#: Ridge added to JᵀJ so that the first picks (rank-deficient) still compare.
RIDGE = 1e-6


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


def parameter_columns(names: Sequence[str]) -> NDArray[np.int64]:
    return np.array([PARAMETER_NAMES.index(n) for n in names], dtype=np.int64)


def scaled_blocks(blocks: NDArray[np.float64], names: Sequence[str]) -> NDArray[np.float64]:
    idx = parameter_columns(names)
    return blocks[..., idx] * PARAMETER_SCALES[idx]


def condition_number(blocks: NDArray[np.float64], identifiable: Sequence[str]) -> float:
    """Condition number of the scaled Jacobian of these locations over ``identifiable``.

    Infinite while the locations cannot yet tell every identifiable parameter
    apart (too few of them, or too alike).
    """
    j = scaled_blocks(np.asarray(blocks), identifiable).reshape(-1, len(identifiable))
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
    j = scaled_blocks(blocks, identifiable)  # (N, 5, p)
    p = j.shape[2]
    if count > j.shape[0]:
        raise ValueError(f"`count` {count} exceeds the {j.shape[0]} candidates")
    info = np.zeros((p, p))
    if start is not None and len(start):
        s = scaled_blocks(start, identifiable).reshape(-1, p)
        info += s.T @ s
    ridge = RIDGE * max(float(np.einsum("nij,nij->", j, j)) / (j.shape[0] * p), 1e-300)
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
    held: NDArray[np.int64] | list[int] = (
        rng.choice(rest, size=validation, replace=False) if validation else []
    )
    planned = [PlannedLocation(k, candidates[i], False) for k, i in enumerate(order)]
    planned += [
        PlannedLocation(locations + k, candidates[int(i)], True) for k, i in enumerate(held)
    ]
    return Plan(
        tuple(planned), ident, weak, predicted, int(seed), tuple(float(h) for h in heights_mm)
    )
