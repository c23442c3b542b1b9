"""What the measurement loop feeds: one listener per concern, after python-can's ``Listener``.

The loop (:class:`~idcmm.daemon.service.loop.Service`) turns each reading into a
tip and hands ``(reading, tip, axis)`` to every listener's :meth:`on_tip`,
and each pedal change to :meth:`on_button`. A listener keeps its own state
and never touches the arm, so the loop stays the one place that does, and
adding a consumer (a recorder, a bridge in-process) is adding a listener:
``Service(…, listeners=[…])`` or :meth:`Service.add_listener`, fed after the
built-in ones. :meth:`on_error` hears each device fault (the loop reconnects
by itself) and :meth:`on_stop` the end of the loop, where a recording
listener flushes.

They run on the loop's thread, at line rate: :meth:`on_tip` must cost no more
than the work it owns (the tip publisher: one ``%`` format and one ``put``;
the counters: one addition). Anything slower belongs at housekeeping or in a
subscriber process. Zenoh's threads only read what the listeners count.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any

from idcmm.calibration.model import KinematicModel
from idcmm.daemon.messages import PointMessage, TipEncoder
from idcmm.daemon.service.points import (
    PEDALS,
    Point,
    PointDetector,
    tip_uncertainty,
    uncertainty_fields,
)
from idcmm.driver.arm import ButtonEvent, JointReading

log = logging.getLogger(__name__)

Vec3 = tuple[float, float, float]


class WallClock:
    """``time.monotonic()`` seconds to wall-clock ns, re-anchored at housekeeping.

    Readings carry monotonic times (immune to clock steps); messages carry the
    wall clock. The offset is refreshed ten times a second, so an NTP slew
    shows within 0.1 s and no packet pays for a ``time.time()`` call.
    """

    __slots__ = ("offset",)

    def __init__(self) -> None:
        self.offset = 0.0
        self.resync()

    def resync(self) -> None:
        """Take the offset from ``time.time()`` read between two ``time.monotonic()``: the
        narrowest of three brackets, so a preemption between the reads (a loaded
        machine) does not shift every stamp until the next resync."""
        mono, wall = time.monotonic, time.time
        best_width, offset = float("inf"), 0.0
        for _ in range(3):
            m0 = mono()
            w = wall()
            m1 = mono()
            if m1 - m0 < best_width:
                best_width, offset = m1 - m0, w - 0.5 * (m0 + m1)
        self.offset = offset

    def ns(self, t: float) -> int:
        return int((t + self.offset) * 1e9)


class Listener:
    """A consumer of the stream; every hook is a no-op, so a listener overrides what it uses."""

    def on_tip(self, reading: JointReading, tip: Vec3, axis: Vec3) -> None:
        """A reading and the tip the model in force made of it."""

    def on_button(self, event: ButtonEvent) -> None:
        """A pedal pressed or released (before the reading that carried it)."""

    def on_calibration(self, digest: str) -> None:
        """A new calibration is in force from the next reading on."""

    def on_error(self, exc: BaseException) -> None:
        """A device fault ended the connection; the loop backs off and reconnects."""

    def on_stop(self) -> None:
        """The loop has stopped: no reading follows (flush here)."""


class TipPublisher(Listener):
    """``idcmm/<arm>/tip``: every reading (or one per ``1/rate_hz`` s), formatted once, put once.

    ``on_first`` is called after the first tip of the process is put (the
    daemon tells systemd it is ready then).
    """

    def __init__(
        self,
        put: Callable[[bytes], Any],
        clock: WallClock,
        *,
        rate_hz: float = 0.0,
        on_first: Callable[[], None] | None = None,
    ) -> None:
        self._put = put
        self._clock = clock
        self._encode: Callable[..., bytes] | None = None
        self._period = 1.0 / rate_hz if rate_hz > 0 else 0.0
        self._next = 0.0
        self._on_first = on_first

    def on_calibration(self, digest: str) -> None:
        self._encode = TipEncoder(digest).encode

    def on_tip(self, reading: JointReading, tip: Vec3, axis: Vec3) -> None:
        t = reading.t
        period = self._period
        if period:
            if t < self._next:
                return
            # keep the average rate; after a gap, start afresh
            self._next = self._next + period if t - self._next < period else t + period
        self._put(
            self._encode(  # type: ignore[misc]
                reading.seq,
                int((t + self._clock.offset) * 1e9),
                reading.t_device,
                tip,
                axis,
                reading.joint_deg,
                reading.buttons,
            )
        )
        if self._on_first is not None:
            first, self._on_first = self._on_first, None
            first()


class UncertainTipPublisher(TipPublisher):
    """:class:`TipPublisher` whose tips carry ``u_mm``, recomputed every ``1/uncertainty_hz`` s.

    One reading's uncertainty costs its Jacobians (:func:`~.points.tip_uncertainty`),
    a hundred times the kinematics: computed for every tip it would cost more
    than the rest of the loop. The budget changes slowly with the pose, so a tip
    carries the one of the pose at most ``1/uncertainty_hz`` s before it. Without
    a covariance in the calibration (``model()`` when it comes into force), tips
    go out as the plain publisher's.
    """

    def __init__(
        self,
        put: Callable[[bytes], Any],
        clock: WallClock,
        *,
        uncertainty_hz: float,
        model: Callable[[], KinematicModel | None],
        rate_hz: float = 0.0,
        on_first: Callable[[], None] | None = None,
    ) -> None:
        if uncertainty_hz <= 0:
            raise ValueError("`uncertainty_hz` must be positive")
        super().__init__(put, clock, rate_hz=rate_hz, on_first=on_first)
        self._model = model
        self._u_period = 1.0 / uncertainty_hz
        self._u_next = -math.inf
        self._u: Vec3 | None = None

    def on_calibration(self, digest: str) -> None:
        enc = TipEncoder(digest)
        plain, with_u = enc.encode, enc.encode_u
        model = self._model()
        if model is None or model.covariance is None:  # no u to compute: plain tips
            self._encode, self._u, self._u_next = plain, None, math.inf
            return

        def encode(
            seq: int,
            t_ns: int,
            t_device: int | None,
            tip: Vec3,
            axis: Vec3,
            joint_deg: tuple[float, ...],
            buttons: int,
        ) -> bytes:
            u = self._u
            if u is None:
                return plain(seq, t_ns, t_device, tip, axis, joint_deg, buttons)
            return with_u(seq, t_ns, t_device, tip, axis, joint_deg, buttons, u)

        self._encode = encode
        self._u, self._u_next = None, -math.inf  # the new calibration's, from the next reading

    def on_tip(self, reading: JointReading, tip: Vec3, axis: Vec3) -> None:
        if reading.t >= self._u_next:
            self._u_next = reading.t + self._u_period
            self._u = tip_uncertainty(self._model(), reading.joint_deg)
        super().on_tip(reading, tip, axis)


class PointPublisher(Listener):
    """``idcmm/<arm>/point``: pedal presses, through :class:`~.points.PointDetector`.

    ``model`` returns the model in force (the loop's), whose covariance gives
    each point its ``u_mm``; a press costs the kinematics and Jacobians of one
    reading, once, after its window has closed.
    """

    def __init__(
        self,
        put: Callable[[bytes], Any],
        clock: WallClock,
        *,
        window_s: float,
        still_mm: float,
        min_samples: int,
        model: Callable[[], KinematicModel | None] = lambda: None,
    ) -> None:
        self._put = put
        self._clock = clock
        self._model = model
        self._window_s = window_s
        self._still_mm = still_mm
        self._detector = PointDetector(window_s, still_mm, min_samples)
        self._digest: str | None = None
        #: points published, and presses refused for too few still samples
        self.sent = 0
        self.rejected = 0

    def on_calibration(self, digest: str) -> None:
        self._digest = digest

    def on_button(self, event: ButtonEvent) -> None:
        if event.pressed:
            self._detector.press(event.t, event.button)

    def on_tip(self, reading: JointReading, tip: Vec3, axis: Vec3) -> None:
        point = self._detector.add(reading.t, tip, axis, reading.joint_deg)
        if point is not None:
            self._emit(point)

    def _emit(self, p: Point) -> None:
        if not p.still or self._digest is None:
            self.rejected += 1
            log.info(
                "pedal %s: only %d of %d samples still within %.3g mm; no point",
                PEDALS[p.button & 1],
                p.n,
                p.window,
                self._still_mm,
            )
            return
        self.sent += 1
        msg = PointMessage(
            seq=self.sent,
            t_ns=self._clock.ns(p.t),
            pedal=PEDALS[p.button & 1],
            button=p.button,
            tip_mm=list(p.tip_mm),
            std_mm=list(p.std_mm),
            axis=list(p.axis),
            n=p.n,
            window_s=self._window_s,
            calibration=self._digest,
            **uncertainty_fields(self._model(), p),
        )
        self._put(msg.model_dump_json(exclude_none=True).encode())


class StreamCounters(Listener):
    """Readings since start and the rate over the last status interval, for ``status``."""

    #: The shortest interval a rate is measured over (status is also built on demand).
    MIN_RATE_WINDOW_S = 0.5

    def __init__(self, now: float) -> None:
        self.packets = 0
        self.rate_hz = 0.0
        self._mark = (now, 0)

    def on_tip(self, reading: JointReading, tip: Vec3, axis: Vec3) -> None:
        self.packets += 1

    def update_rate(self, now: float) -> float:
        t_mark, n_mark = self._mark
        if now - t_mark >= self.MIN_RATE_WINDOW_S:
            rate = (self.packets - n_mark) / (now - t_mark)
            self.rate_hz = rate if math.isfinite(rate) else 0.0
            self._mark = (now, self.packets)
        return self.rate_hz
