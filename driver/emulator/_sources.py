"""Joint sources the driver ships: an arm that never moves and one that wanders.

The emulator knows no kinematics: it asks a *joint source* for five sensor
angles and the buttons at a monotonic time and turns them into counts. The
virtual arms with a kinematic model (``idcmm.calibration.joint_sources``) are
handed in by the daemon, which may import both layers; these two need none.
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol


class JointSource(Protocol):
    """Where the emulator's joints come from."""

    def sample(self, t: float) -> tuple[Sequence[float], int]:
        """(5 joint sensor angles θ in degrees, buttons bitmask) at monotonic time ``t``."""
        ...


@dataclass(frozen=True)
class StaticSource:
    """An arm that never moves (fixtures, transcripts)."""

    joint_deg: tuple[float, ...] = (
        305.48583984375,
        137.0654296875,
        301.81640625,
        0.17578125,
        280.634765625,
    )
    buttons: int = 0

    def sample(self, t: float) -> tuple[Sequence[float], int]:
        return self.joint_deg, self.buttons


class WanderingSource:
    """A slowly wandering arm with a pedal press every ``press_every`` seconds.

    Each joint follows a sum of two slow sines with seeded phases and
    amplitudes of a few degrees around a home-like pose; the right pedal is down
    for ``press_for`` seconds of each period. Deterministic for a given seed.
    """

    def __init__(
        self, seed: int | None = None, *, press_every: float = 5.0, press_for: float = 0.3
    ) -> None:
        rng = random.Random(seed)
        self._t0 = time.monotonic()
        self._terms = [
            (
                centre,
                [
                    (rng.uniform(1.0, 8.0), rng.uniform(0.02, 0.2), rng.uniform(0, 2 * math.pi))
                    for _ in range(2)
                ],
            )
            for centre in (0.0, 130.0, 300.0, 0.0, 280.0)
        ]
        self.press_every = press_every
        self.press_for = press_for

    def sample(self, t: float) -> tuple[Sequence[float], int]:
        s = t - self._t0
        joints = [
            c + sum(a * math.sin(2 * math.pi * f * s + ph) for a, f, ph in terms)
            for c, terms in self._terms
        ]
        buttons = 1 if self.press_every > 0 and (s % self.press_every) < self.press_for else 0
        return joints, buttons


class OffsetSource:
    """Another source whose joint readings are each ``offset_deg`` more: zeros that moved.

    An encoder knocked or a joint's index slipped reads the same arm a fixed
    angle off; the emulator shows such a drift this way (``offset_deg=`` in an
    ``emulator://`` URL), so that a check can be seen to notice it.
    """

    def __init__(self, source: JointSource, offset_deg: Sequence[float]) -> None:
        if len(offset_deg) != 5 or not all(math.isfinite(v) for v in offset_deg):
            raise ValueError(f"`offset_deg` must be 5 finite angles, got {list(offset_deg)}")
        self.inner = source
        self.offset_deg = tuple(float(v) for v in offset_deg)

    def sample(self, t: float) -> tuple[Sequence[float], int]:
        joints, buttons = self.inner.sample(t)
        shifted = [(j + d) % 360.0 for j, d in zip(joints, self.offset_deg, strict=True)]
        return shifted, buttons
