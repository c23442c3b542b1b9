"""The OpenIGTLink bridge: one daemon's stream as a tracker for 3D Slicer, PLUS or MITK.

What clients get (device names configurable, OpenIGTLink header version 1):

* ``TRANSFORM StylusTipToTracker`` at a fixed rate, the newest tip only (or,
  with rate 0, every tip as it arrives): the
  translation is the tip in mm, the rotation a right-handed frame whose z axis is
  the published stylus axis (handle → tip), x carried along continuously
  (:mod:`.stylus_frame`). The message timestamp is the tip's ``t_ns`` (the host
  clock at the packet's arrival), so a client can tell exactly which sample it got.
  Nothing is sent while the arm is not live (daemon gone, arm disconnected) or
  when no new tip came since the last transform: a stale pose never looks live.
* ``POINT Points``: every pedal point of this bridge's lifetime, the whole list
  on each new point (Slicer replaces its markups list with each message).
* ``STRING Pedal``: on each press, ``"<seq> <pedal> x y z"`` (mm).
* ``STRING Status``: the arm's state in a line (``connected``, ``arm
  disconnected: …``, ``daemon of arm 'x' is gone``) on each change.

A new client first gets the current status and the point list. Zenoh callbacks
only store and queue; one timer thread sends the transforms; the fan-out server
(:mod:`.fanout`) never lets one client hold up another.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyigtl

from idcmm.daemon.bridges.fanout import FanOutServer
from idcmm.daemon.bridges.feed import DaemonFeed, FeedPoint, Tip
from idcmm.daemon.bridges.stylus_frame import StylusFrame

log = logging.getLogger(__name__)

#: OpenIGTLink's device name field is 20 bytes.
MAX_DEVICE_NAME = 20


@dataclass(frozen=True)
class IgtlNames:
    """Device names of the four messages."""

    transform: str = "StylusTipToTracker"
    points: str = "Points"
    pedal: str = "Pedal"
    status: str = "Status"

    def __post_init__(self) -> None:
        for field, value in vars(self).items():
            raw = value.encode("ascii", "replace")
            if not value or len(raw) > MAX_DEVICE_NAME or not value.isascii():
                raise ValueError(
                    f"{field} name {value!r}: expected 1 to {MAX_DEVICE_NAME} ASCII characters"
                )


def transform_bytes(
    tip: Tip, frame: StylusFrame, name: str, *, timestamp_s: float | None = None
) -> bytes:
    """The TRANSFORM message of ``tip`` (rotation from ``frame``, which it advances)."""
    m = np.eye(4)
    m[:3, :3] = frame.rotation(tip.axis)
    m[:3, 3] = tip.tip_mm
    ts = tip.t_ns / 1e9 if timestamp_s is None else timestamp_s
    return pyigtl.TransformMessage(m, timestamp=ts, device_name=name).pack()


def points_bytes(points: list[FeedPoint], name: str) -> bytes:
    msg = pyigtl.PointMessage(
        positions=[p.tip_mm for p in points],
        names=[f"P{p.seq}" for p in points],
        timestamp=points[-1].t_ns / 1e9,
        device_name=name,
    )
    return msg.pack()


def string_bytes(text: str, name: str, t_ns: int | None = None) -> bytes:
    ts = time.time() if t_ns is None else t_ns / 1e9
    return pyigtl.StringMessage(text, timestamp=ts, device_name=name).pack()


class IgtlBridge:
    """Feed listener + fan-out server + the transform timer. :meth:`close` stops all."""

    def __init__(
        self,
        session: Any,
        arm: str,
        server: FanOutServer,
        *,
        rate_hz: float = 60.0,
        names: IgtlNames | None = None,
    ) -> None:
        if not rate_hz >= 0 or rate_hz == float("inf"):
            raise ValueError(f"`rate_hz` must be >= 0 (0: every tip), got {rate_hz}")
        self.names = names or IgtlNames()
        self.server = server
        #: 0: no timer, every tip is sent as it arrives
        self.period_s = 1.0 / rate_hz if rate_hz > 0 else 0.0
        self.frame = StylusFrame()
        self._lock = threading.Lock()
        self._latest: Tip | None = None
        #: the feed's verdict as last reported to us; read and written under _lock, so
        #: no transform can follow the Status that says the arm is down
        self._live = False
        self._points: list[FeedPoint] = []
        self._points_msg: bytes | None = None
        self._status_msg = string_bytes("starting", self.names.status)
        self._stop = threading.Event()
        #: counters, for the log and the benchmark
        self.tips_in = 0
        self.transforms_out = 0
        server.greeting = self._greeting
        self.feed = DaemonFeed(session, arm, self)
        self._thread: threading.Thread | None = None
        if self.period_s:
            self._thread = threading.Thread(target=self._run, name="igtl-transforms", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------ FeedListener
    def on_tip(self, tip: Tip) -> None:
        with self._lock:
            self.tips_in += 1
            if self.period_s:
                self._latest = tip
            elif self._live:
                self._send(tip)

    def on_point(self, point: FeedPoint) -> None:
        with self._lock:
            self._points.append(point)
            self._points_msg = points_bytes(self._points, self.names.points)
            msg = self._points_msg
        self.server.send(msg, key=("POINT", self.names.points))
        x, y, z = point.tip_mm
        text = f"{point.seq} {point.pedal} {x:.4f} {y:.4f} {z:.4f}"
        self.server.send(string_bytes(text, self.names.pedal, point.t_ns))

    def on_state(self, live: bool, why: str) -> None:
        msg = string_bytes(why, self.names.status)
        with self._lock:
            self._live = live
            if not live:
                self._latest = None  # no transform from before the break
            self._status_msg = msg
            self.server.send(msg, key=("STRING", self.names.status))

    # ----------------------------------------------------------------- threads
    def _greeting(self) -> list[tuple[Hashable | None, bytes]]:
        with self._lock:
            out: list[tuple[Hashable | None, bytes]] = [
                (("STRING", self.names.status), self._status_msg)
            ]
            if self._points_msg is not None:
                out.append((("POINT", self.names.points), self._points_msg))
        return out

    def _run(self) -> None:
        next_t = time.monotonic()
        while True:
            next_t += self.period_s
            delay = next_t - time.monotonic()
            if delay < -self.period_s:  # fell behind (a stalled machine): do not burst
                next_t = time.monotonic()
                delay = 0.0
            if self._stop.wait(max(delay, 0.0)):
                return
            with self._lock:
                tip, self._latest = self._latest, None
                if tip is None or not self._live:
                    continue
                self._send(tip)

    def _send(self, tip: Tip) -> None:
        """One TRANSFORM (under ``_lock``)."""
        msg = transform_bytes(tip, self.frame, self.names.transform)
        self.server.send(msg, key=("TRANSFORM", self.names.transform))
        self.transforms_out += 1

    @property
    def points(self) -> list[FeedPoint]:
        with self._lock:
            return list(self._points)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self.feed.close()
