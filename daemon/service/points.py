"""Pedal press → digitised point: the tip averaged over the still samples around it.

An operator holds the stylus in place and taps a pedal; the press itself may
jolt the arm a little, and the hand is never perfectly still. So a point is
not the one reading that carried the press: the detector keeps the recent
tips, waits until ``window_s`` after the press, takes every sample within
±``window_s`` of it, keeps those within ``still_mm`` of their per-axis median
(robust to a twitch at either end) and averages them. Too few still samples
means the arm was moving: the press is rejected rather than reported as a
point that never was. The still samples' joint readings are averaged too
(about the first, so a joint resting at its 0/360 wrap averages right): a
point keeps the readings it was made of, for its uncertainty and for being
re-processed with another calibration.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from idcmm.calibration.model import KinematicModel
from idcmm.calibration.uncertainty import NO_COVARIANCE, point_uncertainty

Vec3 = tuple[float, float, float]
#: bit 0 = right (or the single pedal), bit 1 = left
PEDALS: tuple[Literal["right"], Literal["left"]] = ("right", "left")

#: Upper bound of readings per second the window buffer is sized for.
MAX_RATE_HZ = 2000


@dataclass(frozen=True, slots=True)
class Point:
    t: float  # monotonic time of the press
    button: int
    tip_mm: tuple[float, float, float]
    std_mm: tuple[float, float, float]
    axis: tuple[float, float, float]
    n: int  # still samples averaged
    window: int  # samples in the window, still or not
    joint_deg: tuple[float, ...] = ()  # mean joint readings of the still samples

    @property
    def still(self) -> bool:
        return self.n > 0


class PointDetector:
    """Feed it every tip (:meth:`add`) and every press (:meth:`press`); it returns points."""

    def __init__(self, window_s: float = 0.25, still_mm: float = 0.25, min_samples: int = 5):
        self.window_s = window_s
        self.still_mm = still_mm
        self.min_samples = min_samples
        self._recent: deque[tuple[float, Vec3, Vec3, tuple[float, ...]]]
        self._recent = deque(maxlen=int(2 * window_s * MAX_RATE_HZ) + 16)
        self._pending: deque[tuple[float, int]] = deque()

    def press(self, t: float, button: int) -> None:
        self._pending.append((t, button))

    def add(
        self, t: float, tip: Vec3, axis: Vec3, joint_deg: tuple[float, ...] = ()
    ) -> Point | None:
        """Record one reading; returns a point once a press's window has closed."""
        self._recent.append((t, tip, axis, joint_deg))
        if self._pending and t >= self._pending[0][0] + self.window_s:
            return self._finish(*self._pending.popleft())
        return None

    def _finish(self, t_press: float, button: int) -> Point:
        lo, hi = t_press - self.window_s, t_press + self.window_s
        window = [(tip, axis, q) for t, tip, axis, q in self._recent if lo <= t <= hi]
        if not window:
            return Point(t_press, button, (math.nan,) * 3, (math.nan,) * 3, (math.nan,) * 3, 0, 0)
        tips = np.array([w[0] for w in window])
        axes = np.array([w[1] for w in window])
        median = np.median(tips, axis=0)
        still = np.linalg.norm(tips - median, axis=1) <= self.still_mm
        n = int(still.sum())
        if n < self.min_samples:
            return Point(
                t_press, button, tuple(median), (math.nan,) * 3, (math.nan,) * 3, 0, len(window)
            )
        mean = tips[still].mean(axis=0)
        std = tips[still].std(axis=0, ddof=1) if n > 1 else np.zeros(3)
        ax = axes[still].mean(axis=0)
        ax /= np.linalg.norm(ax)
        joints = mean_joints([w[2] for w, keep in zip(window, still, strict=True) if keep])
        return Point(t_press, button, _t3(mean), _t3(std), _t3(ax), n, len(window), joints)


def uncertainty_fields(model: KinematicModel | None, p: Point) -> dict[str, Any]:
    """The point message's ``joint_deg``, ``u_mm``, ``cov_mm2`` or ``u_note``, for ``p``.

    The budget of :func:`idcmm.calibration.uncertainty.point_uncertainty` at
    the point's mean readings, its sample scatter averaged over its ``n``.
    """
    if not p.joint_deg:
        return {}
    out: dict[str, Any] = {"joint_deg": [round(v, 5) for v in p.joint_deg]}
    if model is None or model.covariance is None:
        return {**out, "u_note": NO_COVARIANCE}
    scatter = math.sqrt(sum(v * v for v in p.std_mm))
    u = point_uncertainty(
        model, model.covariance, [p.joint_deg], samples=[p.n], scatter_mm=[scatter]
    )
    cov = u.covariance[0]
    out["u_mm"] = [round(float(v), 6) for v in u.u_mm[0]]
    out["cov_mm2"] = [[float(f"{v:.6g}") for v in row] for row in cov]
    return out


def tip_uncertainty(
    model: KinematicModel | None, joint_deg: tuple[float, ...]
) -> tuple[float, float, float] | None:
    """One streamed reading's per-axis standard uncertainty (mm), or None without covariance.

    The same budget as a point's (:func:`uncertainty_fields`) for one reading:
    the calibration's part and one reading's resolution and repeatability,
    nothing averaged. It costs the Jacobians of the reading (about 0.65 ms),
    so the tip stream recomputes it only every ``1/tip_uncertainty_hz`` s.
    """
    if model is None or model.covariance is None:
        return None
    u = point_uncertainty(model, model.covariance, [joint_deg]).u_mm[0]
    return (float(u[0]), float(u[1]), float(u[2]))


def tip_uncertainty_note(hz: float, model: KinematicModel | None) -> str:
    """What the status says of the tips' ``u_mm``: that they carry it, or how to get it."""
    if model is None or model.covariance is None:
        return f"tips and points carry no u_mm: {NO_COVARIANCE}"
    if hz > 0:
        return (
            f"u_mm on every tip, recomputed every {1 / hz:.3g} s at the pose then (one "
            "reading's budget, not averaged)"
        )
    return (
        "tips carry no u_mm (tip_uncertainty_hz = 0): pedal points and captures carry u_mm "
        "and their covariance; `idcmmd run --tip-uncertainty HZ` (or tip_uncertainty_hz, "
        "e.g. 2) puts it on every tip, recomputed HZ times a second"
    )


def mean_joints(readings: list[tuple[float, ...]]) -> tuple[float, ...]:
    """The mean of joint readings (degrees in [0, 360)), each joint taken about its first."""
    if not readings or not readings[0]:
        return ()
    q = np.asarray(readings, dtype=np.float64)
    d = np.mod(q - q[0] + 180.0, 360.0) - 180.0
    return tuple(float(v) for v in np.mod(q[0] + d.mean(axis=0), 360.0))


def _t3(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))
