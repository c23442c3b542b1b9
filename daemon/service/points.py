"""Pedal press → digitised point: the tip averaged over the still samples around it.

An operator holds the stylus in place and taps a pedal; the press itself may
jolt the arm a little, and the hand is never perfectly still. So a point is
not the one reading that carried the press: the detector keeps the recent
tips, waits until ``window_s`` after the press, takes every sample within
±``window_s`` of it, keeps those within ``still_mm`` of their per-axis median
(robust to a twitch at either end) and averages them. Too few still samples
means the arm was moving: the press is rejected rather than reported as a
point that never was.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

PEDALS = ("right", "left")  # bit 0 = right (or the single pedal), bit 1 = left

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

    @property
    def still(self) -> bool:
        return self.n > 0


class PointDetector:
    """Feed it every tip (:meth:`add`) and every press (:meth:`press`); it returns points."""

    def __init__(self, window_s: float = 0.25, still_mm: float = 0.25, min_samples: int = 5):
        self.window_s = window_s
        self.still_mm = still_mm
        self.min_samples = min_samples
        self._recent: deque[tuple[float, tuple[float, float, float], tuple[float, float, float]]]
        self._recent = deque(maxlen=int(2 * window_s * MAX_RATE_HZ) + 16)
        self._pending: deque[tuple[float, int]] = deque()

    def press(self, t: float, button: int) -> None:
        self._pending.append((t, button))

    def add(
        self, t: float, tip: tuple[float, float, float], axis: tuple[float, float, float]
    ) -> Point | None:
        """Record one reading; returns a point once a press's window has closed."""
        self._recent.append((t, tip, axis))
        if self._pending and t >= self._pending[0][0] + self.window_s:
            return self._finish(*self._pending.popleft())
        return None

    def _finish(self, t_press: float, button: int) -> Point:
        lo, hi = t_press - self.window_s, t_press + self.window_s
        window = [(tip, axis) for t, tip, axis in self._recent if lo <= t <= hi]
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
        return Point(t_press, button, _t3(mean), _t3(std), _t3(ax), n, len(window))


def _t3(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))
