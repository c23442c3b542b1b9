"""The uncertainty of anything computed from measured points: a fit, a frame, a length.

The GUM's law of propagation: a result ``y = g(X)`` of points ``X`` (N, 3)
has the covariance ``S C Sᵀ``, with ``S = ∂g/∂X`` its sensitivities and ``C``
the points' joint covariance (:class:`~.uncertainty.PointUncertainty`). ``C``
is never formed: its parts common to all points (the calibration, the ball)
are factors ``F`` and give ``(S F)(S F)ᵀ``, so a sphere's diameter, which the
calibration's error shifts alike at every point, keeps that error whole;
each point's own part (the joints) adds point by point.

``S`` comes from central differences of ``g`` itself, one coordinate of one
point at a time (``6 N`` evaluations): any result (an iterative fit, a 3-2-1
frame) without its derivatives written out. Steps of ``step_mm`` (1 µm) are
far above a fit's convergence (1e-14 relative) and far below where a fit of
points measured to micrometres bends.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from idcmm.calibration.uncertainty import PointUncertainty

Array = NDArray[np.float64]

#: The finite-difference step of the sensitivities (mm).
STEP_MM = 1e-3


def sensitivities(
    fn: Callable[[Array], ArrayLike], points_mm: ArrayLike, *, step_mm: float = STEP_MM
) -> tuple[Array, Array]:
    """``g(X)`` (Q,) and its derivatives by each coordinate of each point (Q, N, 3)."""
    x = np.asarray(points_mm, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"`points_mm` must have shape (N, 3), got {x.shape}")
    if not step_mm > 0:
        raise ValueError(f"`step_mm` must be positive, got {step_mm}")
    value = np.atleast_1d(np.asarray(fn(x), dtype=np.float64))
    s = np.empty((value.size, x.shape[0], 3))
    for i in range(x.shape[0]):
        for k in range(3):
            up, down = x.copy(), x.copy()
            up[i, k] += step_mm
            down[i, k] -= step_mm
            diff = np.asarray(fn(up), dtype=np.float64) - np.asarray(fn(down), dtype=np.float64)
            s[:, i, k] = np.atleast_1d(diff) / (2.0 * step_mm)
    return value, s


@dataclass(frozen=True)
class Propagated:
    """A result's value (Q,) and its covariance (Q, Q) by part: calibration, ball, joints."""

    value: Array
    calibration: Array
    ball: Array
    joints: Array

    @property
    def covariance(self) -> Array:
        return self.calibration + self.ball + self.joints


def propagate_sensitivities(value: Array, s: Array, points: PointUncertainty) -> Propagated:
    """A result ``value`` (Q,) with sensitivities ``s`` (Q, N, 3) to ``points``, and its parts."""
    if s.shape[1:] != (points.n, 3):
        raise ValueError(f"sensitivities for {s.shape[1]} points, given {points.n}")

    def common(factor: Array) -> Array:
        d = np.einsum("qni,nik->qk", s, factor)
        return d @ d.T

    joints = np.einsum("qni,nij,pnj->qp", s, points.joints, s)
    return Propagated(
        np.asarray(value, dtype=np.float64),
        common(points.calibration_factor),
        common(points.ball_factor),
        0.5 * (joints + joints.T),
    )


def propagate(
    fn: Callable[[Array], ArrayLike], points: PointUncertainty, *, step_mm: float = STEP_MM
) -> Propagated:
    """``g`` of the points and its covariance by part (see the module's docstring)."""
    return propagate_sensitivities(*sensitivities(fn, points.points_mm, step_mm=step_mm), points)
