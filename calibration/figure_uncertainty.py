"""The expanded uncertainty of a verification or check figure: a hole pair's length, a δ.

Each figure is a function of measured points, so it takes their uncertainty
(:mod:`.uncertainty`) through the law of propagation (:mod:`.propagation`):

* the calibration's covariance, correlated between the points (a hole pair's
  two holes, a place's articulations are measured with one calibration);
* the joint noise (resolution and repeatability of the calibration's noise
  model) plus each reading's own window scatter, averaged by its samples;
* the seating of the stylus ball, each point its own, isotropic: a hole's
  (:attr:`~.solver.noise.NoiseModel.seating_hole_mm`) for a hole pair, the
  cone's for an articulation.

A model without a covariance states no uncertainty: these functions then
return ``None`` and the figure is reported without U
(:data:`~.uncertainty.NO_COVARIANCE`). ``U = k·u``, ``k = 2``
(:data:`~.features.K_COVERAGE`).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from idcmm.calibration.features import K_COVERAGE
from idcmm.calibration.model import N_JOINTS, KinematicModel
from idcmm.calibration.propagation import Propagated, propagate
from idcmm.calibration.uncertainty import PointUncertainty, point_uncertainty

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Readings:
    """Still readings (n, 5) with their window scatter (n, 5) and sample counts (n,), if known."""

    joint_deg: Array
    joint_std_deg: Array | None = None
    samples: Array | None = None

    @property
    def n(self) -> int:
        return int(np.asarray(self.joint_deg).reshape(-1, N_JOINTS).shape[0])


def measured_points(
    model: KinematicModel, readings: Readings, *, seating_mm: float
) -> PointUncertainty | None:
    """The readings' tips under ``model`` with their budget and the seating; ``None``: no U."""
    if model.covariance is None:
        return None
    points = point_uncertainty(
        model,
        model.covariance,
        np.asarray(readings.joint_deg, dtype=np.float64).reshape(-1, N_JOINTS),
        joint_std_deg=readings.joint_std_deg,
        samples=readings.samples,
    )
    return replace(points, joints=points.joints + seating_mm**2 * np.eye(3))


def expanded(result: Propagated) -> Array:
    """Each value's expanded uncertainty ``k·u`` (Q,)."""
    return K_COVERAGE * np.sqrt(np.clip(np.diag(result.covariance), 0.0, None))


def length_propagated(model: KinematicModel, hole0: Readings, hole1: Readings) -> Propagated | None:
    """Hole pairs' lengths |p⁰ − p¹| (M,) with their covariance (M, M) by part; ``None``: no U."""
    if model.covariance is None:
        return None
    seat = model.covariance.noise.seating_hole_mm
    p0 = measured_points(model, hole0, seating_mm=seat)
    p1 = measured_points(model, hole1, seating_mm=seat)
    assert p0 is not None and p1 is not None
    m = p0.n

    def lengths(x: Array) -> Array:
        return np.asarray(np.linalg.norm(x[:m] - x[m:], axis=1), dtype=np.float64)

    return propagate(lengths, PointUncertainty.concatenate([p0, p1]))


def length_expanded(model: KinematicModel, hole0: Readings, hole1: Readings) -> Array | None:
    """Each hole pair's length error's expanded uncertainty U (M,), mm; ``None``: no U."""
    result = length_propagated(model, hole0, hole1)
    return None if result is None else expanded(result)


def spat_figures(points_mm: Array, sizes: Sequence[int]) -> Array:
    """δ of every articulation, each place's span, and the pooled 2σ, as one vector.

    ``points_mm`` (N, 3) holds the places' tips one place after another,
    ``sizes`` how many each place has.
    """
    deltas, spans = [], []
    ss, dof, start = 0.0, 0, 0
    for n in sizes:
        p = points_mm[start : start + n]
        start += n
        d = np.linalg.norm(p - p.mean(axis=0), axis=1)
        deltas.append(d)
        diff = p[:, np.newaxis, :] - p[np.newaxis, :, :]
        spans.append(float(np.sqrt(np.max(np.sum(diff**2, axis=2)))))
        ss += float(np.sum(d**2))
        dof += n - 1
    return np.concatenate([*deltas, spans, [2.0 * np.sqrt(ss / dof)]])


@dataclass(frozen=True)
class SpatExpanded:
    """The articulation test's expanded uncertainties: per δ (by place), per span, of 2σ."""

    deviations_mm: tuple[Array, ...]
    spans_mm: Array
    two_sigma_mm: float


def spat_expanded(model: KinematicModel, places: Sequence[Readings]) -> SpatExpanded | None:
    """U of every δ, every place's span and the pooled 2σ; ``None`` when ``model`` states no U.

    All places are propagated together, so the calibration's part stays
    correlated between them (it is one calibration's error).
    """
    if model.covariance is None:
        return None
    seat = model.covariance.noise.seating_cone_mm
    parts = [measured_points(model, r, seating_mm=seat) for r in places]
    points = PointUncertainty.concatenate([p for p in parts if p is not None])
    sizes = [r.n for r in places]
    u = expanded(propagate(lambda x: spat_figures(x, sizes), points))
    bounds = np.cumsum([0, *sizes])
    deviations = tuple(u[a:b] for a, b in itertools.pairwise(bounds))
    k = len(sizes)
    return SpatExpanded(deviations, u[bounds[-1] : bounds[-1] + k], float(u[-1]))


def readings_of(
    joint_deg: ArrayLike, joint_std_deg: ArrayLike | None = None, samples: ArrayLike | None = None
) -> Readings:
    """:class:`Readings` from plain arrays."""
    q = np.asarray(joint_deg, dtype=np.float64).reshape(-1, N_JOINTS)
    s = None if joint_std_deg is None else np.asarray(joint_std_deg, dtype=np.float64)
    n = None if samples is None else np.asarray(samples, dtype=np.float64)
    return Readings(q, s, n)
