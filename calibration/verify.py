"""Performance verification of a calibrated arm, in the manner of ISO 10360-12 / ASME B89.4.22.

A calibration is only as good as its proof, and the proof must come from
readings the calibration never saw, taken over the whole working volume. Two
of the standards' tests can be done with what is on the bench:

* the **length test** (E_Uni-like): the two-hole cuboid's certified length D
  measured at N locations spread over several heights (the plate and spacer
  blocks), over orientations and out to near the reach limit, with the wrist
  turned over at every other one. The error of location *j* is
  ``E_j = |p⁰_j − p¹_j| − D`` (signed); the test reports every ``E_j``, their
  maximum magnitude, mean and standard deviation, and passes when every
  ``|E_j|`` is within the maximum permissible error.
* the **single-point articulation test** (SPAT, L_Dia-like): the stylus tip
  seated in one conical seat and the arm swung through several articulations
  (the stylus tilted in different directions, the wrist normal or turned
  over) at each of several places. Each articulation's tip ``p_i`` deviates
  from the mean of its place by ``δ_i = |p_i − p̄|``; the test reports each
  ``δ_i``, the maximum, and ``2σ`` with ``σ = √(Σ δ_i² / Σ (n_place − 1))``
  pooled over the places (ASME B89.4.22's 2s_SPAT), and the largest
  distance between two tips of one place (a diameter, L_Dia-like); it
  passes when the maximum ``δ`` is within the maximum permissible error.

Both tests are functions of the recorded *readings* and a model, so one set of
readings evaluates the nominal and the calibrated model side by side: what the
calibration bought, with nothing else changed.

The plan (:func:`plan_verification`) is made with a model of the arm: the
true arm's when emulating (the virtual operator needs its joint angles), the
nominal otherwise (a technician needs only the words). An articulation set
keeps every joint's readings within half a turn of each other, so no joint
crosses its reading's wrap at 0/360 between articulations: the paper's
``γ = f·θ + e`` with ``f ≠ 1`` jumps by ``360·(f − 1)`` there, an artefact
of the model rather than a property of the arm.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from idcmm.calibration.decision import (
    DEFAULT_DECISION_RULE,
    Conformance,
    DecisionRule,
    decide,
    decided_json,
    worst,
)
from idcmm.calibration.features import K_COVERAGE
from idcmm.calibration.figure_uncertainty import (
    Readings,
    SpatExpanded,
    length_expanded,
    spat_expanded,
)
from idcmm.calibration.fixture import Articulation, SpatPlace
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.planning.articulations import (
    plan_articulations,
)
from idcmm.calibration.planning.verification import (
    VerificationPlan,
    describe_length_location,
    plan_length,
    plan_verification,
)
from idcmm.calibration.session import InsertionRecord, Session, SpatRecord
from idcmm.calibration.uncertainty import NO_COVARIANCE


# ------------------------------------------------------------------- the statistics
def _at_max(values: NDArray[np.float64], expanded: NDArray[np.float64] | None) -> float | None:
    """The expanded uncertainty of the largest value (the figure a summary reports)."""
    return None if expanded is None else float(expanded[int(np.argmax(values))])


def _passed(decision: Conformance | None) -> bool | None:
    return None if decision is None else decision is Conformance.PASS


def _u(values: NDArray[np.float64] | None, k: int) -> float | None:
    return None if values is None else float(values[k])


@dataclass(frozen=True)
class LengthResult:
    """The length test of one model: every location's error and the summary."""

    certified_mm: float
    locations: tuple[int, ...]
    measured_mm: NDArray[np.float64]
    mpe_mm: float | None = None
    #: Each location's expanded uncertainty U (k = 2) of E, mm; ``None``: the model states none.
    expanded_mm: NDArray[np.float64] | None = None
    rule: DecisionRule = DEFAULT_DECISION_RULE

    @property
    def errors_mm(self) -> NDArray[np.float64]:
        """Measured minus certified length at each location (signed)."""
        return self.measured_mm - self.certified_mm

    @property
    def n(self) -> int:
        return int(self.measured_mm.size)

    @property
    def max_abs_mm(self) -> float:
        return float(np.max(np.abs(self.errors_mm)))

    @property
    def mean_mm(self) -> float:
        return float(np.mean(self.errors_mm))

    @property
    def std_mm(self) -> float:
        """Sample standard deviation of the errors (0 for one location)."""
        return float(np.std(self.errors_mm, ddof=1)) if self.n > 1 else 0.0

    @property
    def max_abs_expanded_mm(self) -> float | None:
        """U of the largest |E| (that location's); ``None`` when the model states none."""
        return _at_max(np.abs(self.errors_mm), self.expanded_mm)

    @property
    def passed(self) -> bool | None:
        """Decided PASS (``None``: no MPE given, or guarded without U)."""
        return _passed(self.decision)

    @property
    def decision(self) -> Conformance | None:
        """PASS, FAIL or INDETERMINATE under the rule; ``None`` as for :attr:`passed`."""
        if self.mpe_mm is None:
            return None
        return decide(np.abs(self.errors_mm), self.expanded_mm, self.mpe_mm, self.rule)

    def to_json(self) -> dict[str, Any]:
        return {
            "certified_mm": self.certified_mm,
            "n": self.n,
            "max_abs_mm": self.max_abs_mm,
            "max_abs_U_mm": self.max_abs_expanded_mm,
            "mean_mm": self.mean_mm,
            "std_mm": self.std_mm,
            **decided_json(np.abs(self.errors_mm), self.expanded_mm, self.mpe_mm, self.rule),
            "locations": [
                {
                    "location": loc,
                    "measured_mm": float(m),
                    "error_mm": float(e),
                    "U_mm": _u(self.expanded_mm, k),
                }
                for k, (loc, m, e) in enumerate(
                    zip(self.locations, self.measured_mm, self.errors_mm, strict=True)
                )
            ],
        }


def length_statistics(
    measured_mm: ArrayLike,
    certified_mm: float,
    *,
    locations: Sequence[int] | None = None,
    mpe_mm: float | None = None,
    expanded_mm: ArrayLike | None = None,
    rule: DecisionRule = DEFAULT_DECISION_RULE,
) -> LengthResult:
    """A :class:`LengthResult` from measured lengths (M,), the certified length, their U (M,)."""
    m = np.asarray(measured_mm, dtype=np.float64).reshape(-1)
    if m.size == 0:
        raise ValueError("the length test needs at least one location")
    if not np.all(np.isfinite(m)):
        raise ValueError("`measured_mm` must be finite")
    locs = tuple(range(m.size)) if locations is None else tuple(int(v) for v in locations)
    if len(locs) != m.size:
        raise ValueError(f"`locations` has {len(locs)} entries for {m.size} lengths")
    if mpe_mm is not None and not mpe_mm > 0:
        raise ValueError(f"the length MPE must be positive, got {mpe_mm}")
    u = None if expanded_mm is None else np.asarray(expanded_mm, dtype=np.float64).reshape(-1)
    if u is not None and u.shape != m.shape:
        raise ValueError(f"`expanded_mm` has {u.size} entries for {m.size} lengths")
    m.setflags(write=False)
    return LengthResult(float(certified_mm), locs, m, mpe_mm, u, DecisionRule(rule))


def _readings(q: ArrayLike | Readings) -> Readings:
    return q if isinstance(q, Readings) else Readings(np.asarray(q, dtype=np.float64))


def length_test(
    model: KinematicModel,
    q0: ArrayLike | Readings,
    q1: ArrayLike | Readings,
    certified_mm: float,
    *,
    locations: Sequence[int] | None = None,
    mpe_mm: float | None = None,
    rule: DecisionRule = DEFAULT_DECISION_RULE,
) -> LengthResult:
    """The length test of ``model`` on readings of hole 0 and hole 1, each (M, 5).

    Readings given as :class:`Readings` bring their window scatter into each
    location's U; a model with a covariance states U, one without does not.
    """
    r0, r1 = _readings(q0), _readings(q1)
    p0, _ = model.tip_and_axis(r0.joint_deg)
    p1, _ = model.tip_and_axis(r1.joint_deg)
    if p0.shape != p1.shape:
        raise ValueError(f"`q0` and `q1` differ in shape: {p0.shape} and {p1.shape}")
    return length_statistics(
        np.linalg.norm(p0 - p1, axis=1),
        certified_mm,
        locations=locations,
        mpe_mm=mpe_mm,
        expanded_mm=length_expanded(model, r0, r1) if p0.shape[0] else None,
        rule=rule,
    )


@dataclass(frozen=True)
class SpatPlaceResult:
    """One place of the articulation test: the tips, their mean, each deviation from it."""

    place: int
    articulations: tuple[int, ...]
    points_mm: NDArray[np.float64]
    #: Each δ's expanded uncertainty U (k = 2), mm; ``None``: the model states none.
    expanded_mm: NDArray[np.float64] | None = None
    span_expanded_mm: float | None = None

    @property
    def centre_mm(self) -> NDArray[np.float64]:
        return self.points_mm.mean(axis=0)

    @property
    def deviations_mm(self) -> NDArray[np.float64]:
        """δ_i = |p_i − p̄| for each articulation."""
        return np.linalg.norm(self.points_mm - self.centre_mm, axis=1)

    @property
    def n(self) -> int:
        return int(self.points_mm.shape[0])

    @property
    def max_mm(self) -> float:
        return float(self.deviations_mm.max())

    @property
    def two_sigma_mm(self) -> float:
        """2·√(Σ δ² / (n − 1)) over this place."""
        return 2.0 * math.sqrt(float(np.sum(self.deviations_mm**2)) / (self.n - 1))

    @property
    def span_mm(self) -> float:
        """The largest distance between two articulations' tips (L_Dia-like: a diameter)."""
        diff = self.points_mm[:, np.newaxis, :] - self.points_mm[np.newaxis, :, :]
        return float(np.sqrt(np.max(np.sum(diff**2, axis=2))))

    @property
    def max_expanded_mm(self) -> float | None:
        """U of the largest δ of this place."""
        return _at_max(self.deviations_mm, self.expanded_mm)

    def to_json(self) -> dict[str, Any]:
        return {
            "place": self.place,
            "n": self.n,
            "centre_mm": self.centre_mm.tolist(),
            "max_mm": self.max_mm,
            "max_U_mm": self.max_expanded_mm,
            "two_sigma_mm": self.two_sigma_mm,
            "span_mm": self.span_mm,
            "span_U_mm": self.span_expanded_mm,
            "articulations": [
                {
                    "articulation": a,
                    "point_mm": p.tolist(),
                    "deviation_mm": float(d),
                    "U_mm": _u(self.expanded_mm, k),
                }
                for k, (a, p, d) in enumerate(
                    zip(self.articulations, self.points_mm, self.deviations_mm, strict=True)
                )
            ],
        }


@dataclass(frozen=True)
class SpatResult:
    """The articulation test of one model over all its places."""

    places: tuple[SpatPlaceResult, ...]
    mpe_mm: float | None = None
    #: The pooled 2σ's expanded uncertainty U (k = 2), mm; ``None``: the model states none.
    two_sigma_expanded_mm: float | None = None
    rule: DecisionRule = DEFAULT_DECISION_RULE

    @property
    def n(self) -> int:
        return sum(p.n for p in self.places)

    @property
    def deviations_mm(self) -> NDArray[np.float64]:
        """Every articulation's δ, place after place."""
        return np.concatenate([p.deviations_mm for p in self.places])

    @property
    def expanded_mm(self) -> NDArray[np.float64] | None:
        """Every δ's U, place after place; ``None`` when the model states none."""
        parts = [p.expanded_mm for p in self.places]
        return None if any(u is None for u in parts) else np.concatenate(parts)  # type: ignore[arg-type]

    @property
    def max_expanded_mm(self) -> float | None:
        """U of the largest δ."""
        return _at_max(self.deviations_mm, self.expanded_mm)

    @property
    def span_expanded_mm(self) -> float | None:
        """U of the largest span."""
        spans = np.array([p.span_mm for p in self.places])
        us = [p.span_expanded_mm for p in self.places]
        return None if any(u is None for u in us) else us[int(np.argmax(spans))]

    @property
    def max_mm(self) -> float:
        """The largest deviation of any articulation from the mean of its place."""
        return max(p.max_mm for p in self.places)

    @property
    def two_sigma_mm(self) -> float:
        """2σ pooled over the places: 2·√(Σ δ² / Σ (n_place − 1))."""
        ss = sum(float(np.sum(p.deviations_mm**2)) for p in self.places)
        dof = sum(p.n - 1 for p in self.places)
        return 2.0 * math.sqrt(ss / dof)

    @property
    def span_mm(self) -> float:
        """The largest distance between two tips of one place, over the places."""
        return max(p.span_mm for p in self.places)

    @property
    def passed(self) -> bool | None:
        """Decided PASS (``None``: as for the length test)."""
        return _passed(self.decision)

    @property
    def decision(self) -> Conformance | None:
        """PASS, FAIL or INDETERMINATE under the rule; ``None`` as for :attr:`passed`."""
        if self.mpe_mm is None:
            return None
        return decide(self.deviations_mm, self.expanded_mm, self.mpe_mm, self.rule)

    def to_json(self) -> dict[str, Any]:
        return {
            "n": self.n,
            "max_mm": self.max_mm,
            "max_U_mm": self.max_expanded_mm,
            "two_sigma_mm": self.two_sigma_mm,
            "two_sigma_U_mm": self.two_sigma_expanded_mm,
            "span_mm": self.span_mm,
            "span_U_mm": self.span_expanded_mm,
            **decided_json(self.deviations_mm, self.expanded_mm, self.mpe_mm, self.rule),
            "places": [p.to_json() for p in self.places],
        }


def spat_statistics(
    points_by_place: Mapping[int, ArrayLike],
    *,
    articulations: Mapping[int, Sequence[int]] | None = None,
    mpe_mm: float | None = None,
    expanded: SpatExpanded | None = None,
    rule: DecisionRule = DEFAULT_DECISION_RULE,
) -> SpatResult:
    """A :class:`SpatResult` from tip positions (n, 3) per place (n ≥ 2 each).

    ``expanded`` holds the figures' U for the places in sorted order.
    """
    if not points_by_place:
        raise ValueError("the articulation test needs at least one place")
    if mpe_mm is not None and not mpe_mm > 0:
        raise ValueError(f"the SPAT MPE must be positive, got {mpe_mm}")
    out: list[SpatPlaceResult] = []
    for place in sorted(points_by_place):
        pts = np.asarray(points_by_place[place], dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 2:
            raise ValueError(
                f"place {place}: need at least 2 tip positions of 3 coordinates, got {pts.shape}"
            )
        arts = (
            tuple(range(pts.shape[0]))
            if articulations is None
            else tuple(int(a) for a in articulations[place])
        )
        if len(arts) != pts.shape[0]:
            raise ValueError(f"place {place}: {len(arts)} articulation ids for {pts.shape[0]} tips")
        pts.setflags(write=False)
        k = len(out)
        if expanded is None:
            out.append(SpatPlaceResult(int(place), arts, pts))
            continue
        u = expanded.deviations_mm[k]
        if u.shape != (pts.shape[0],):
            raise ValueError(f"place {place}: {u.size} uncertainties for {pts.shape[0]} tips")
        out.append(SpatPlaceResult(int(place), arts, pts, u, float(expanded.spans_mm[k])))
    two_sigma_u = None if expanded is None else expanded.two_sigma_mm
    return SpatResult(tuple(out), mpe_mm, two_sigma_u, DecisionRule(rule))


def spat_test(
    model: KinematicModel,
    readings_by_place: Mapping[int, ArrayLike | Readings],
    *,
    articulations: Mapping[int, Sequence[int]] | None = None,
    mpe_mm: float | None = None,
    rule: DecisionRule = DEFAULT_DECISION_RULE,
) -> SpatResult:
    """The articulation test of ``model`` on readings (n, 5) per place (U as in the length test)."""
    places = sorted(readings_by_place)
    readings = [_readings(readings_by_place[p]) for p in places]
    points = {p: model.tip_and_axis(r.joint_deg)[0] for p, r in zip(places, readings, strict=True)}
    usable = all(r.n >= 2 for r in readings)
    expanded = spat_expanded(model, readings) if usable and readings else None
    return spat_statistics(
        points, articulations=articulations, mpe_mm=mpe_mm, expanded=expanded, rule=rule
    )


# ------------------------------------------------------------------ the comparison
@dataclass(frozen=True)
class Verification:
    """Both tests for several models from one set of readings (nominal, calibrated, …)."""

    models: dict[str, dict[str, Any]]
    length: dict[str, LengthResult] = field(default_factory=dict)
    spat: dict[str, SpatResult] = field(default_factory=dict)
    session: dict[str, Any] = field(default_factory=dict)
    rule: DecisionRule = DEFAULT_DECISION_RULE

    def improvement(
        self, baseline: str = "nominal", against: str = "calibrated"
    ) -> dict[str, float]:
        """How many times smaller ``against``'s figures are than ``baseline``'s."""
        out: dict[str, float] = {}

        def ratio(a: float, b: float) -> float:
            return a / b if b > 0 else math.inf

        if baseline in self.length and against in self.length:
            a, b = self.length[baseline], self.length[against]
            out["length_max_abs"] = ratio(a.max_abs_mm, b.max_abs_mm)
            out["length_rms"] = ratio(
                float(np.sqrt(np.mean(a.errors_mm**2))), float(np.sqrt(np.mean(b.errors_mm**2)))
            )
        if baseline in self.spat and against in self.spat:
            a2, b2 = self.spat[baseline], self.spat[against]
            out["spat_max"] = ratio(a2.max_mm, b2.max_mm)
            out["spat_two_sigma"] = ratio(a2.two_sigma_mm, b2.two_sigma_mm)
        return out

    @property
    def passed(self) -> bool | None:
        """Every test of the last model (the one under verification) decided PASS."""
        return _passed(self.decision)

    @property
    def decision(self) -> Conformance | None:
        """The last model's tests combined: any FAIL, else any INDETERMINATE, else PASS."""
        name = list(self.models)[-1]
        return worst(
            [r.decision for r in (self.length.get(name), self.spat.get(name)) if r is not None]
        )

    def to_json(self) -> dict[str, Any]:
        names = list(self.models)
        return {
            "format": "idcmm-verification/1",
            "session": self.session,
            "models": self.models,
            "verified_model": names[-1],
            "length": {n: r.to_json() for n, r in self.length.items()},
            "spat": {n: r.to_json() for n, r in self.spat.items()},
            "improvement": {k: _finite(v) for k, v in self.improvement().items()},
            "decision_rule": {"name": str(self.rule), "text": self.rule.text},
            "coverage_factor": K_COVERAGE,
            "passed": self.passed,
            "decision": None if self.decision is None else str(self.decision),
        }


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def verify_session(
    session: Session,
    models: Mapping[str, KinematicModel],
    *,
    tests: Sequence[str] = ("length", "spat"),
    mpe_length_mm: float | None = None,
    mpe_spat_mm: float | None = None,
    certified_mm: float | None = None,
    sources: Mapping[str, str] | None = None,
    rule: DecisionRule = DEFAULT_DECISION_RULE,
) -> Verification:
    """Evaluate the recorded readings with every model; the last model is the one verified.

    The length test uses every complete location (certified length: the
    session's fixture D unless ``certified_mm``); the articulation test every
    place with at least two articulations recorded. Each model with a
    covariance states every figure's U (with each reading's window scatter);
    ``rule`` decides each test against its MPE.
    """
    if not models:
        raise ValueError("`models` must name at least one model")
    unknown = [t for t in tests if t not in ("length", "spat")]
    if unknown:
        raise ValueError(f"unknown tests {unknown}; expected 'length' and/or 'spat'")
    d = session.hole_distance_mm if certified_mm is None else float(certified_mm)
    length: dict[str, LengthResult] = {}
    spat: dict[str, SpatResult] = {}
    if "length" in tests:
        locs = session.complete_locations()
        if not locs:
            raise ValueError(f"{session.path}: no complete length-test location recorded")
        r0, r1 = (_recorded([session.insertions[(j, h)] for j in locs]) for h in (0, 1))
        for name, model in models.items():
            length[name] = length_test(
                model, r0, r1, d, locations=locs, mpe_mm=mpe_length_mm, rule=rule
            )
    if "spat" in tests:
        by_place = {p: v for p, v in session.spat_readings().items() if len(v[0]) >= 2}
        if not by_place:
            raise ValueError(f"{session.path}: no articulation-test place with 2 articulations")
        arts = {p: a for p, (a, _) in by_place.items()}
        readings = {p: _recorded([session.spat[(p, a)] for a in arts[p]]) for p in arts}
        for name, model in models.items():
            spat[name] = spat_test(
                model, readings, articulations=arts, mpe_mm=mpe_spat_mm, rule=rule
            )
    info = {
        name: {
            "digest": m.digest(),
            "source": (sources or {}).get(name, ""),
            "uncertainty": "from its covariance" if m.covariance is not None else NO_COVARIANCE,
        }
        for name, m in models.items()
    }
    return Verification(
        info,
        length,
        spat,
        {"path": session.path, "digest": session.digest, "certified_mm": d},
        DecisionRule(rule),
    )


def _recorded(records: Sequence[InsertionRecord | SpatRecord]) -> Readings:
    """Recorded still readings with each one's window scatter and samples."""
    return Readings(
        np.array([r.joint_deg for r in records], dtype=np.float64).reshape(-1, 5),
        np.array([r.joint_std_deg for r in records], dtype=np.float64).reshape(-1, 5),
        np.array([r.samples for r in records], dtype=np.float64),
    )


__all__ = [
    "Articulation",
    "LengthResult",
    "SpatPlace",
    "SpatPlaceResult",
    "SpatResult",
    "Verification",
    "VerificationPlan",
    "describe_length_location",
    "length_statistics",
    "length_test",
    "plan_articulations",
    "plan_length",
    "plan_verification",
    "spat_statistics",
    "spat_test",
    "verify_session",
]
