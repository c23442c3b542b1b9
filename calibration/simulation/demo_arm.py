"""The demo joint source: an arm that wanders by itself and presses the pedal when still."""

from __future__ import annotations

import math
import random
import threading
from collections.abc import Sequence

from idcmm.calibration.ik import joint_corrections, reading_from_gamma_one
from idcmm.calibration.model import N_JOINTS, KinematicModel

#: Default per-sample jitter of the joint sources (degrees), the paper preset's noise.
SAMPLE_JITTER_DEG = 0.004


def smoothstep(x: float) -> float:
    """0 → 1 with zero slope at both ends (continuous velocity at start and stop)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    return x * x * (3.0 - 2.0 * x)


class DemoArm:
    """A slowly wandering arm that pauses every few seconds and presses the pedal.

    The motion is a sum of two sinusoids per joint around a comfortable pose in
    front of the arm (``center_deg``; by default the paper arm's, tip 20…140 mm
    above the base, stylus pointing down), evaluated at a *warped* time that
    stands still during pauses: each cycle
    is ``move_s`` of motion (eased in and out) and ``hold_s`` still, with bit 0
    pressed for ``press_s`` starting ``press_at_s`` into the pause. The pose
    range keeps every joint clear of its reading's wrap-around, so the tip
    never jumps. ``sample`` is a pure function of ``t`` apart from the jitter.
    """

    #: The middle of the motion and the amplitude of each joint (true angles γ, deg).
    CENTER_DEG = (35.0, 50.0, -30.0, 30.0, 160.0)
    AMPLITUDE_DEG = (25.0, 8.0, 12.0, 20.0, 15.0)
    #: The same kind of pose for a MicroScribe 3DX, whose joints count the other way
    #: round: CENTER_DEG there holds the stylus up, 320 mm above the base. This one
    #: points it down at a part 200 mm in front, tip 30…125 mm above the base.
    CENTER_3DX_DEG = (35.0, -60.0, -140.0, -180.0, 160.0)

    def __init__(
        self,
        true_model: KinematicModel,
        *,
        seed: int | None = None,
        noise_deg: float = SAMPLE_JITTER_DEG,
        move_s: float = 4.0,
        hold_s: float = 2.0,
        press_at_s: float = 0.8,
        press_s: float = 0.15,
        center_deg: Sequence[float] | None = None,
    ) -> None:
        if noise_deg < 0:
            raise ValueError(f"`noise_deg` must be non-negative, got {noise_deg}")
        center = tuple(float(c) for c in (self.CENTER_DEG if center_deg is None else center_deg))
        if len(center) != N_JOINTS:
            raise ValueError(f"`center_deg` must have {N_JOINTS} angles, got {len(center)}")
        self.center_deg = center
        if move_s <= 0 or hold_s <= 0:
            raise ValueError("`move_s` and `hold_s` must be positive")
        if not (press_at_s >= 0 and press_at_s + press_s <= hold_s):
            raise ValueError("the pedal press must fit inside the pause (`press_at_s` + `press_s`)")
        self.model = true_model
        self.noise_deg = float(noise_deg)
        self.move_s = float(move_s)
        self.hold_s = float(hold_s)
        self.press_at_s = float(press_at_s)
        self.press_s = float(press_s)
        e, f = joint_corrections(true_model)
        self._e = tuple(float(x) for x in e)
        self._f = tuple(float(x) for x in f)
        shape = random.Random(seed if seed is not None else 0)
        # Two components per joint: periods of 20-50 s of warped time, weights summing to 1.
        self._terms = tuple(
            tuple(
                (w, 2.0 * math.pi / shape.uniform(20.0, 50.0), shape.uniform(0.0, 2.0 * math.pi))
                for w in (0.6, 0.4)
            )
            for _ in range(N_JOINTS)
        )
        self._jitter = random.Random(None if seed is None else seed + 1)
        self._lock = threading.Lock()

    @property
    def period_s(self) -> float:
        return self.move_s + self.hold_s

    def _warped(self, t: float) -> tuple[float, float]:
        """(warped time, seconds into the pause or -1 while moving)."""
        k = math.floor(t / self.period_s)
        u = t - k * self.period_s
        s = k * self.move_s + self.move_s * smoothstep(u / self.move_s)
        return s, (u - self.move_s if u >= self.move_s else -1.0)

    def gamma(self, t: float) -> tuple[float, ...]:
        """The true joint angles γ (deg) at time ``t``, without jitter."""
        s, _ = self._warped(t)
        return tuple(
            c + a * sum(w * math.sin(om * s + ph) for w, om, ph in terms)
            for c, a, terms in zip(self.center_deg, self.AMPLITUDE_DEG, self._terms, strict=True)
        )

    def holding(self, t: float) -> bool:
        """True while the arm stands still (the pause of the current cycle)."""
        return self._warped(t)[1] >= 0.0

    def buttons(self, t: float) -> int:
        into = self._warped(t)[1]
        return 0x01 if self.press_at_s <= into < self.press_at_s + self.press_s else 0

    def sample(self, t: float) -> tuple[tuple[float, ...], int]:
        """Sensor readings θ (deg, [0, 360)) and the button mask at monotonic time ``t``."""
        g = self.gamma(t)
        if self.noise_deg > 0:
            with self._lock:
                g = tuple(x + self._jitter.gauss(0.0, self.noise_deg) for x in g)
        return reading_from_gamma_one(self._e, self._f, g), self.buttons(t)
