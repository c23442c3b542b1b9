"""The interim check: a two-minute test of the arm against what its calibration predicts.

Between calibrations an arm is checked briefly and often (ISO 10360-12's
interim checks): one place of the conical seat with a few articulations and
a few pairs of the cuboid's holes (:func:`plan_check`), planned from a fixed
seed so that every check puts the fixture in the same places (a check
station left on the bench). Two comparisons, each a χ² of the differences
weighted by their stated covariance against its 99th percentile, so an arm
whose uncertainty statement is honest is called drifted in 1 % of checks:

* **the figures**, which need nothing remembered: every pair's length error
  ``E_j = |p⁰ − p¹| − D`` and every articulation's offset ``p_i − p̄`` from
  the seat's mean, against zero, with their joint covariance from the
  calibration's covariance (correlated between all of them), the joint
  noise and the seating. A stylus bent or loose, a link changed show here;
* **the positions**: every hole and articulation tip against where the
  *reference check* measured it: the first check after this calibration
  was installed. The same poses under the same calibration: its part
  cancels, the joint noise and the seating count twice. A joint's zero that
  moved shows here and hardly in the figures: 0.02° on joint 2 turns all
  beyond it about joint 2's axis, moving a tip 0.1 mm or more at the seat,
  yet changing a 40 mm length by less than 0.006 mm.

The verdict is *consistent* when both are within their limits, else
*drifted*, with the figure that departs most and what to do
(:attr:`CheckResult.advice`). Each check appends a line to a history file
(:mod:`.check_history`), which the daemon's status reads back.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2, norm

from idcmm.calibration.check_history import Verdict
from idcmm.calibration.figure_uncertainty import Readings, measured_points
from idcmm.calibration.fileio import atomic_write_text
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.planning.verification import VerificationPlan, plan_verification
from idcmm.calibration.propagation import propagate
from idcmm.calibration.session import Session
from idcmm.calibration.uncertainty import PointUncertainty, contact_jacobians

Array = NDArray[np.float64]

REFERENCE_FORMAT = "idcmm-check-reference/1"
#: The check's readings: hole pairs of the cuboid, articulations in the one seat.
#: An articulation costs 5 s and a pair 32 s at the bench, and each gives one
#: point against the reference (a pair two): two pairs keep the length test,
#: twelve articulations find a joint's zero to u ≈ 0.003° (bench/check.py).
CHECK_PAIRS = 2
CHECK_ARTICULATIONS = 12
#: The plan's seed: the same places every time (a check station).
CHECK_SEED = 0
#: Probability of calling an arm that has not drifted drifted, per comparison.
FALSE_ALARM = 0.01


#: The bench-time model (issue 18's): seconds to place the cuboid, to insert
#: the ball in one hole and press, to place the cone seat, to take one articulation.
PLACEMENT_S = 20.0
INSERTION_S = 6.0
SEAT_PLACEMENT_S = 20.0
ARTICULATION_S = 5.0


def bench_time_s(plan: VerificationPlan) -> float:
    """How long a person takes at the bench for ``plan``, by the time model above."""
    pairs = len(plan.length)
    articulations = sum(len(place.articulations) for place in plan.spat)
    return (
        pairs * (PLACEMENT_S + 2 * INSERTION_S)
        + len(plan.spat) * SEAT_PLACEMENT_S
        + articulations * ARTICULATION_S
    )


def plan_check(model: KinematicModel, *, seed: int = CHECK_SEED) -> VerificationPlan:
    """The check's places: :data:`CHECK_PAIRS` hole pairs and one seat (as ``verify`` plans)."""
    return plan_verification(
        model, seed=seed, locations=CHECK_PAIRS, places=1, articulations=CHECK_ARTICULATIONS
    )


@dataclass(frozen=True)
class Chi2:
    """One comparison: its statistic's ``value`` and the ``limit`` it may reach.

    ``kind`` says which: ``"chi2"`` (``dof`` degrees of freedom) or
    ``"max|z|"`` (the largest of ``dof`` normalised values, Bonferroni's limit).
    """

    value: float
    dof: int
    limit: float
    kind: str = "chi2"

    @property
    def consistent(self) -> bool:
        return self.value <= self.limit

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind, "value": self.value, "dof": self.dof, "limit": self.limit}


def _max_z(values: Array, expanded: Array) -> Chi2:
    """The largest ``|v| / u`` of independent-ish values against Bonferroni's two-sided limit."""
    z = np.abs(values) / np.maximum(expanded / 2.0, 1e-30)
    limit = float(norm.ppf(1.0 - FALSE_ALARM / (2 * z.size)))
    return Chi2(float(z.max()), int(z.size), limit, "max|z|")


def _chi2(r: Array, cov: Array) -> Chi2:
    """``rᵀ C⁺ r`` over the directions ``C`` states (a singular C: p_i − p̄ sum to zero)."""
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    keep = w > 1e-9 * max(float(w.max()), 1e-30)
    z = (v[:, keep].T @ r) / np.sqrt(w[keep])
    dof = int(keep.sum())
    return Chi2(float(z @ z), dof, float(chi2.ppf(1.0 - FALSE_ALARM, dof)))


# ----------------------------------------------------------------------- readings
@dataclass(frozen=True)
class CheckReadings:
    """A check session's still readings: hole 0 and hole 1 of each pair, the seat's."""

    hole0: Readings
    hole1: Readings
    seat: Readings
    hole_distance_mm: float

    @property
    def labels(self) -> list[str]:
        """One name per point, in the order of :meth:`points`."""
        m = self.hole0.n
        return [
            *(f"pair {j + 1} hole 0" for j in range(m)),
            *(f"pair {j + 1} hole 1" for j in range(m)),
            *(f"seat articulation {i + 1}" for i in range(self.seat.n)),
        ]

    def points(self, model: KinematicModel) -> PointUncertainty:
        """Every point with its budget and seating (the model must state its covariance)."""
        assert model.covariance is not None
        hole, cone = model.covariance.noise.seating_hole_mm, model.covariance.noise.seating_cone_mm
        parts = [
            measured_points(model, self.hole0, seating_mm=hole),
            measured_points(model, self.hole1, seating_mm=hole),
            measured_points(model, self.seat, seating_mm=cone),
        ]
        return PointUncertainty.concatenate([p for p in parts if p is not None])


def check_readings(session: Session) -> CheckReadings:
    """The readings of a complete check session (``ValueError`` saying what is missing)."""

    def readings(records: Sequence[Any]) -> Readings:
        return Readings(
            np.array([r.joint_deg for r in records], dtype=np.float64).reshape(-1, 5),
            np.array([r.joint_std_deg for r in records], dtype=np.float64).reshape(-1, 5),
            np.array([r.samples for r in records], dtype=np.float64),
        )

    locs = session.complete_locations()
    places = session.spat_readings()
    if not locs or not places or len(places[min(places)][0]) < 2:
        raise ValueError(f"{session.path}: a check needs hole pairs and two articulations")
    place = min(places)
    return CheckReadings(
        readings([session.insertions[(j, 0)] for j in locs]),
        readings([session.insertions[(j, 1)] for j in locs]),
        readings([session.spat[(place, a)] for a in places[place][0]]),
        session.hole_distance_mm,
    )


# ---------------------------------------------------------------------- reference
@dataclass(frozen=True)
class CheckReference:
    """Where the reference check measured every point, under which calibration and plan."""

    calibration_digest: str
    plan_digest: str
    taken: str
    labels: tuple[str, ...]
    points_mm: Array

    def matches(self, calibration_digest: str, plan_digest: str, n: int) -> bool:
        return (self.calibration_digest, self.plan_digest, len(self.labels)) == (
            calibration_digest,
            plan_digest,
            n,
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "format": REFERENCE_FORMAT,
            "calibration_digest": self.calibration_digest,
            "plan_digest": self.plan_digest,
            "taken": self.taken,
            "points": [
                {"label": lab, "point_mm": p.tolist()}
                for lab, p in zip(self.labels, self.points_mm, strict=True)
            ],
        }

    @classmethod
    def from_json(cls, doc: Mapping[str, Any]) -> CheckReference:
        if doc.get("format") != REFERENCE_FORMAT:
            raise ValueError(f"check reference: expected format {REFERENCE_FORMAT!r}")
        try:
            return cls(
                str(doc["calibration_digest"]),
                str(doc["plan_digest"]),
                str(doc["taken"]),
                tuple(str(p["label"]) for p in doc["points"]),
                np.array([p["point_mm"] for p in doc["points"]], dtype=np.float64).reshape(-1, 3),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"check reference: missing or malformed field ({exc})") from None


def read_reference(path: Path) -> CheckReference | None:
    """The reference kept at ``path``, or ``None`` when there is none (or it cannot be read)."""
    try:
        return CheckReference.from_json(json.loads(path.read_text(encoding="utf-8")))
    except (OSError, ValueError):
        return None


def write_reference(reference: CheckReference, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(reference.to_json(), indent=2) + "\n")


def plan_digest(plan: VerificationPlan) -> str:
    import hashlib

    return hashlib.sha256(json.dumps(plan.to_json(), sort_keys=True).encode()).hexdigest()[:16]


# ---------------------------------------------------------------------- the check
@dataclass(frozen=True)
class Departure:
    """One figure and its expanded uncertainty (k = 2), for the verdict's sentence."""

    what: str
    value: float
    expanded: float
    unit: str = "mm"

    @property
    def ratio(self) -> float:
        return abs(self.value) / self.expanded if self.expanded > 0 else math.inf

    def describe(self) -> str:
        digits = 4 if self.unit == "deg" else 3
        unit = "°" if self.unit == "deg" else f" {self.unit}"
        return f"{self.what} {self.value:+.{digits}f}{unit} (U {self.expanded:.{digits}f}{unit})"

    def to_json(self) -> dict[str, Any]:
        u = self.unit
        return {"what": self.what, f"value_{u}": self.value, f"U_{u}": self.expanded}


@dataclass(frozen=True)
class Positions:
    """The positions against the reference: the χ² of all, each joint's zero shift, each point."""

    all: Chi2
    zeros: Chi2
    zero_shifts: tuple[Departure, ...]
    moved: tuple[Departure, ...]

    @property
    def consistent(self) -> bool:
        return self.all.consistent and self.zeros.consistent

    def to_json(self) -> dict[str, Any]:
        return {
            "all": self.all.to_json(),
            "zeros": self.zeros.to_json(),
            "zero_shifts": [d.to_json() for d in self.zero_shifts],
            "moved": [d.to_json() for d in self.moved],
        }


@dataclass(frozen=True)
class CheckResult:
    """A check's comparisons, verdict and the figures behind it."""

    figures: Chi2
    positions: Positions | None
    length_errors: tuple[Departure, ...]
    deviations: tuple[Departure, ...]
    reference: CheckReference
    new_reference: bool

    @property
    def verdict(self) -> Verdict:
        ok = self.figures.consistent and (self.positions is None or self.positions.consistent)
        return Verdict.CONSISTENT if ok else Verdict.DRIFTED

    @property
    def worst(self) -> Departure:
        """The figure furthest out for its uncertainty (a joint's zero first, when it moved)."""
        pos = self.positions
        if pos is not None and not pos.zeros.consistent:
            return max(pos.zero_shifts, key=lambda d: d.ratio)
        pool = [*self.length_errors, *self.deviations, *(pos.moved if pos else ())]
        return max(pool, key=lambda d: d.ratio)

    @property
    def advice(self) -> str:
        """What to do next, in one sentence."""
        if self.verdict is Verdict.CONSISTENT:
            if self.new_reference:
                return (
                    "this check is the reference for the installed calibration: later checks "
                    "compare every position with it (leave the seat and the cuboid where they are)"
                )
            return "nothing to do: the arm agrees with its calibration"
        if self.positions is not None and not self.positions.consistent:
            return (
                "if the seat or the cuboid was moved since the reference check, take a new "
                "reference (idcmmd check --new-reference); otherwise the arm has drifted: "
                "recalibrate (idcmmd calibrate --install)"
            )
        return (
            "check that the stylus is tight and the ball clean, then recalibrate "
            "(idcmmd calibrate --install)"
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "verdict": str(self.verdict),
            "worst": self.worst.to_json(),
            "advice": self.advice,
            "figures": self.figures.to_json(),
            "positions": None if self.positions is None else self.positions.to_json(),
            "reference": {"taken": self.reference.taken, "new": self.new_reference},
            "length_errors": [d.to_json() for d in self.length_errors],
            "deviations": [d.to_json() for d in self.deviations],
        }


def _along(cov: Array, d: Array) -> float:
    """The expanded uncertainty (k = 2) of a difference ``d`` along its own direction."""
    n = float(np.linalg.norm(d))
    u = d / n if n > 0 else np.array([1.0, 0.0, 0.0])
    return 2.0 * math.sqrt(max(float(u @ cov @ u), 0.0))


def _figures(
    readings: CheckReadings, points: PointUncertainty
) -> tuple[Chi2, tuple[Departure, ...], tuple[Departure, ...]]:
    """The pairs' length errors and the seat's offsets against zero, jointly."""
    m, d = readings.hole0.n, readings.hole_distance_mm

    def residuals(x: Array) -> Array:
        lengths = np.linalg.norm(x[:m] - x[m : 2 * m], axis=1) - d
        seat = x[2 * m :]
        return np.concatenate([lengths, (seat - seat.mean(axis=0)).ravel()])

    prop = propagate(residuals, points)
    u = 2.0 * np.sqrt(np.clip(np.diag(prop.covariance), 0.0, None))
    lengths = tuple(
        Departure(f"pair {j + 1}'s length error", float(prop.value[j]), float(u[j]))
        for j in range(m)
    )
    off = prop.value[m:].reshape(-1, 3)
    cov = prop.covariance[m:, m:]
    deviations = tuple(
        Departure(
            f"seat articulation {i + 1}'s distance from the seat's mean",
            float(np.linalg.norm(off[i])),
            _along(cov[3 * i : 3 * i + 3, 3 * i : 3 * i + 3], off[i]),
        )
        for i in range(off.shape[0])
    )
    return _chi2(prop.value, prop.covariance), lengths, deviations


def _positions(
    model: KinematicModel, readings: CheckReadings, points: PointUncertainty, ref: CheckReference
) -> Positions:
    """Every point against the reference, and the joints' zero shifts that explain them best.

    The same poses under the same calibration, so its part cancels: the
    differences ``Δp_i`` have twice each point's joint-and-seating covariance
    ``C_i``. A joint zero moved by ``δ`` shifts each point by ``J_i δ`` (``J_i``
    its reading Jacobian): weighted least squares ``δ = A⁻¹ Σ J_iᵀ C_i⁻¹ Δp_i``
    with ``A = Σ J_iᵀ C_i⁻¹ J_i``, each joint's shift against its own standard
    uncertainty (the largest of the five, Bonferroni's limit): a zero's drift
    is seen though each point alone moves less than its noise.
    """
    delta = points.points_mm - ref.points_mm
    cov = 2.0 * points.joints
    weights = np.linalg.inv(cov)
    q = np.concatenate(
        [readings.hole0.joint_deg, readings.hole1.joint_deg, readings.seat.joint_deg]
    )
    _, _, _, jac = contact_jacobians(model, q)
    z2 = float(np.einsum("ni,nij,nj->", delta, weights, delta))
    dof = delta.size
    a = np.einsum("nik,nij,njl->kl", jac, weights, jac)
    b = np.einsum("nik,nij,nj->k", jac, weights, delta)
    a_inv = np.linalg.pinv(a)
    shift = a_inv @ b
    u = 2.0 * np.sqrt(np.clip(np.diag(a_inv), 0.0, None))
    shifts = tuple(
        Departure(f"joint {k + 1}'s zero", float(shift[k]), float(u[k]), "deg") for k in range(5)
    )
    moved = tuple(
        Departure(f"{lab} from the reference", float(np.linalg.norm(dv)), _along(c, dv))
        for lab, dv, c in zip(ref.labels, delta, cov, strict=True)
    )
    return Positions(
        Chi2(z2, dof, float(chi2.ppf(1.0 - FALSE_ALARM, dof))), _max_z(shift, u), shifts, moved
    )


def evaluate_check(
    readings: CheckReadings,
    model: KinematicModel,
    *,
    plan: str,
    reference: CheckReference | None,
    now: datetime,
) -> CheckResult:
    """Compare a check's readings with ``model`` (which must state its covariance).

    ``plan`` is the plan's digest; a ``reference`` of another calibration or
    plan is not compared with: this check becomes the new reference.
    """
    if model.covariance is None:
        raise ValueError("the calibration states no uncertainty (it has no covariance)")
    points = readings.points(model)
    figures, lengths, deviations = _figures(readings, points)
    labels = tuple(readings.labels)
    digest = model.digest()
    if reference is None or not reference.matches(digest, plan, len(labels)):
        new = CheckReference(digest, plan, now.isoformat(), labels, points.points_mm.copy())
        return CheckResult(figures, None, lengths, deviations, new, True)
    positions = _positions(model, readings, points, reference)
    return CheckResult(figures, positions, lengths, deviations, reference, False)
