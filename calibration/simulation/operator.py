"""The virtual operator: a joint source that does what a guided flow asks of a person.

The emulator (``idcmm.driver.emulator``) knows no kinematics; it asks a *joint
source* ``sample(t) -> (θ deg ×5, buttons)`` at monotonic time ``t`` and turns
the angles into counts. The sources here move a true arm model in true joint
angles γ and report what its sensors would read (the inverse of Eq. 11, θ in
[0, 360)) with a little per-sample jitter:

* :class:`DemoArm` wanders by itself: smooth sinusoidal motion of every joint,
  holding still every few seconds with a pedal press (bit 0) in the pause —
  enough for ``idcmmd run --emulate`` to publish a moving tip and pedal points.
* :class:`VirtualOperator` does what it is told (go to a pose, insert the
  stylus in a fixture hole, wave the arm around), for emulated guided
  calibration and verification.

Both compute a sample in plain Python (no numpy per call), so an emulator can
sample them for every packet.
"""

from __future__ import annotations

import math
import random
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from idcmm.calibration.ik import joint_corrections, reading_from_gamma_one, solve_branch
from idcmm.calibration.model import N_JOINTS, KinematicModel
from idcmm.calibration.simulation.demo_arm import SAMPLE_JITTER_DEG, DemoArm, smoothstep

if TYPE_CHECKING:
    from idcmm.calibration.fixture import Placement


@dataclass(frozen=True, slots=True)
class _Segment:
    """One stretch of an operator's plan, from ``t0`` to ``t1`` (monotonic seconds)."""

    t0: float
    t1: float
    kind: str  # "move" (eased from start to end), "hold" (still at end), "wander"
    start: tuple[float, ...]
    end: tuple[float, ...]
    buttons: int = 0
    #: For "wander": per joint (amplitude deg, angular frequency rad/s, phase rad).
    wobble: tuple[tuple[float, float, float], ...] = ()

    def gamma(self, t: float) -> tuple[float, ...]:
        if self.kind == "move":
            s = smoothstep((t - self.t0) / (self.t1 - self.t0))
            return tuple(a + (b - a) * s for a, b in zip(self.start, self.end, strict=True))
        if self.kind == "wander":
            # An envelope that starts and ends at zero, so the arm leaves and returns smoothly.
            env = math.sin(math.pi * min(max((t - self.t0) / (self.t1 - self.t0), 0.0), 1.0))
            return tuple(
                c + env * amp * math.sin(om * (t - self.t0) + ph)
                for c, (amp, om, ph) in zip(self.end, self.wobble, strict=True)
            )
        return self.end


#: A virtual pedal press lasts until this many samples have seen it, however late.
PRESS_MIN_SAMPLES = 3


class VirtualOperator:
    """A technician at the arm who does what the prompts say, as a joint source.

    Commands (``go_to``, ``insert``, ``move_freely``) return at once and queue
    a plan of timed segments starting at ``time.monotonic()`` (or when the
    previous command ends); ``sample(t)`` reads the plan at the emulator's
    monotonic time ``t``. A ``go_to`` moves for ``move_s`` (eased), settles for
    ``settle_s``, holds still for ``hold_s``, presses the pedal bit for
    ``press_s`` and releases it, then stays put. Each seating lands within
    ``noise_deg`` (Gaussian, per joint) of the commanded angles, the way a
    stylus never sits twice the same in a hole; every sample also jitters by
    ``jitter_deg``. Thread-safe: commands and samples may come from
    different threads.
    """

    def __init__(
        self,
        true_model: KinematicModel,
        *,
        seed: int | None = None,
        noise_deg: float = SAMPLE_JITTER_DEG,
        jitter_deg: float = SAMPLE_JITTER_DEG,
        move_s: float = 0.25,
        settle_s: float = 0.1,
        hold_s: float = 0.5,
        press_s: float = 0.15,
        home_gamma_deg: Sequence[float] = DemoArm.CENTER_DEG,
    ) -> None:
        if noise_deg < 0 or jitter_deg < 0:
            raise ValueError("`noise_deg` and `jitter_deg` must be non-negative")
        if move_s <= 0 or settle_s < 0 or hold_s < 0 or press_s <= 0:
            raise ValueError("`move_s` and `press_s` must be positive, `settle_s`, `hold_s` >= 0")
        if len(home_gamma_deg) != N_JOINTS:
            raise ValueError(f"`home_gamma_deg` must have {N_JOINTS} angles")
        self.model = true_model
        self.noise_deg = float(noise_deg)
        self.jitter_deg = float(jitter_deg)
        self.move_s, self.settle_s = float(move_s), float(settle_s)
        self.hold_s, self.press_s = float(hold_s), float(press_s)
        e, f = joint_corrections(true_model)
        self._e = tuple(float(x) for x in e)
        self._f = tuple(float(x) for x in f)
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._pose = tuple(float(x) for x in home_gamma_deg)  # where the plan ends
        self._plan: list[_Segment] = []
        self._end = -math.inf
        #: The latest press, until :data:`PRESS_MIN_SAMPLES` samples have seen it: a starved
        #: emulator thread that samples only after the press ended still sends it (late,
        #: never not at all), in more than one packet (the host may refuse one).
        self._unseen_press: _Segment | None = None
        self._press_samples = 0

    # ------------------------------------------------------------------ commands
    def _start(self) -> float:
        return max(time.monotonic(), self._end)

    def _append(self, segments: list[_Segment]) -> None:
        self._plan.extend(segments)
        self._end = segments[-1].t1
        self._pose = segments[-1].end
        # Keep the plan short: whatever ended more than a few seconds ago is history.
        horizon = time.monotonic() - 5.0
        while len(self._plan) > 1 and self._plan[0].t1 < horizon:
            self._plan.pop(0)

    def go_to(self, gamma_deg: ArrayLike, *, press: int | None = 0x01) -> None:
        """Move smoothly to true joint angles γ (deg), hold still, press and release ``press``.

        Each joint turns the short way round, so γ and γ ± 360 are the same target.
        """
        target = tuple(float(x) for x in np.asarray(gamma_deg, dtype=np.float64).reshape(-1))
        if len(target) != N_JOINTS or not all(math.isfinite(x) for x in target):
            raise ValueError(f"`gamma_deg` must be {N_JOINTS} finite angles, got {gamma_deg!r}")
        with self._lock:
            # Each joint turns the short way round; the seating misses by noise_deg.
            seated = tuple(
                p + (x - p + 180.0) % 360.0 - 180.0 + self._rng.gauss(0.0, self.noise_deg)
                for p, x in zip(self._pose, target, strict=True)
            )
            t = self._start()
            t_move = t + self.move_s
            t_still = t_move + self.settle_s + self.hold_s
            segments = [
                _Segment(t, t_move, "move", self._pose, seated),
                _Segment(t_move, t_still, "hold", seated, seated),
            ]
            if press is not None:
                self._unseen_press = _Segment(
                    t_still, t_still + self.press_s, "hold", seated, seated, press
                )
                self._press_samples = 0
                segments.append(self._unseen_press)
                # A moment still after the release, so the release is seen as a separate packet.
                segments.append(
                    _Segment(
                        t_still + self.press_s, t_still + 2 * self.press_s, "hold", seated, seated
                    )
                )
            self._append(segments)

    def insert(self, placement: Placement, hole: int, *, press: int | None = 0x01) -> None:
        """Seat the stylus in hole 0 or 1 of ``placement`` (IK on the true arm), as ``go_to``."""
        if hole not in (0, 1):
            raise ValueError(f"`hole` must be 0 or 1, got {hole!r}")
        point = np.asarray(placement.holes_mm, dtype=np.float64)[hole][np.newaxis, :]
        axis = np.asarray(placement.axis, dtype=np.float64)[np.newaxis, :]
        flipped = np.array([bool(placement.wrist_flipped)])
        gamma, ok, reasons = solve_branch(self.model, point, axis, flipped)
        if not ok[0]:
            raise ValueError(f"cannot seat the stylus in hole {hole}: {reasons[0]}")
        self.go_to(gamma[0], press=press)

    def move_freely(self, seconds: float) -> None:
        """Swing the arm around its current pose for ``seconds`` (never still), then stop there."""
        if not seconds > 0:
            raise ValueError(f"`seconds` must be positive, got {seconds}")
        with self._lock:
            wobble = tuple(
                (
                    self._rng.uniform(3.0, 8.0),
                    2.0 * math.pi / self._rng.uniform(0.6, 1.5),
                    self._rng.uniform(0.0, 2.0 * math.pi),
                )
                for _ in range(N_JOINTS)
            )
            t = self._start()
            self._append([_Segment(t, t + seconds, "wander", self._pose, self._pose, 0, wobble)])

    def idle(self) -> bool:
        """True when the last command has been carried out (the pedal released)."""
        with self._lock:
            return time.monotonic() >= self._end

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until :meth:`idle` (or ``timeout`` seconds); returns :meth:`idle`."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.idle():
            with self._lock:
                wait = self._end - time.monotonic()
            if deadline is not None:
                wait = min(wait, deadline - time.monotonic())
                if wait <= 0:
                    break
            time.sleep(max(wait, 0.001))
        return self.idle()

    # ------------------------------------------------------------------- samples
    def gamma_and_buttons(self, t: float) -> tuple[tuple[float, ...], int]:
        """True joint angles γ (no jitter) and buttons at monotonic time ``t``."""
        with self._lock:
            pressed = self._unseen_press
            if pressed is not None and t >= pressed.t0:
                self._press_samples += 1
                if self._press_samples >= PRESS_MIN_SAMPLES:
                    self._unseen_press = None
                if t >= pressed.t1:
                    return pressed.end, pressed.buttons
            plan = self._plan
            for seg in reversed(plan):
                if seg.t0 <= t:
                    if t < seg.t1:
                        return seg.gamma(t), seg.buttons
                    return seg.end, 0
            return (plan[0].start if plan else self._pose), 0

    def sample(self, t: float) -> tuple[tuple[float, ...], int]:
        """Sensor readings θ (deg, [0, 360)) and the button mask at monotonic time ``t``."""
        g, buttons = self.gamma_and_buttons(t)
        if self.jitter_deg > 0:
            with self._lock:
                g = tuple(x + self._rng.gauss(0.0, self.jitter_deg) for x in g)
        return reading_from_gamma_one(self._e, self._f, g), buttons
