"""The emulator: a :class:`~._device.Device` served on a real pty or TCP port by one thread.

The device model (:mod:`._device`) decides what the arm answers; this module
owns the rest: the line (:mod:`._lines`), the clock, the pacing and the faults
(:mod:`._faults`, which submit what they do to this thread as callables).
Output is paced at 10 bits per byte at the device's current baud rate, and a
reply starts only after the request's last byte has arrived (the host's bytes
cost line time too), so rates and latencies measured against it are those of a
real line. Every standard packet is journalled with the
monotonic time its last byte was written. Faults are applied on the device's
output, except a stall, which also swallows input.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import random
import select
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from .. import protocol as P
from ..memory import MemoryDeviceEnd, MemoryLine, MemoryTransport
from ..params import DH05Block
from ._device import (
    AUTOBAUD_ATTEMPTS,
    DEFAULT_COUNTS_PER_REV,
    DEFAULT_IDENTITY,
    BaudChange,
    Device,
    Output,
    Packet,
)
from ._faults import FaultInjector
from ._lines import Line, PtyLine, TcpLine
from ._sources import JointSource

log = logging.getLogger(__name__)

#: How often a change-triggered stream looks at the source.
CHANGE_POLL = 0.002
_CATCH_UP = 0.003


@dataclass(frozen=True, slots=True)
class PacketRecord:
    """One standard packet the emulator wrote, for comparing sent with received."""

    t_written: float  # monotonic time the packet's last byte was written
    counts: tuple[int, ...]
    joint_deg: tuple[float, ...]
    buttons: int
    data: bytes


# ------------------------------------------------------------------------ lines
class Emulator:
    """An arm on a pseudo-terminal, a TCP port or an in-memory line, serving a joint source."""

    def __init__(
        self,
        source: JointSource,
        *,
        identity: dict[str, str] | None = None,
        dh05: DH05Block | None = None,
        counts_per_rev: Sequence[int] = DEFAULT_COUNTS_PER_REV,
        baudrate: int = 115200,
        seed: int | None = None,
        journal: Callable[[PacketRecord], None] | None = None,
        autobaud_attempts: int = AUTOBAUD_ATTEMPTS,
        home_counts: Sequence[int] | None = None,
        tap: Callable[[str, bytes], None] | None = None,
    ) -> None:
        now = time.monotonic()
        #: what the arm does with each request (its connection, identity, stream)
        self.device = Device(
            source,
            identity=identity,
            dh05=dh05,
            counts_per_rev=counts_per_rev,
            baudrate=baudrate,
            autobaud_attempts=autobaud_attempts,
            home_counts=home_counts,
            now=now,
        )
        self.journal = journal
        #: Sees every byte on the line: ``tap(">", host bytes)``, ``tap("<", device bytes)``.
        self.tap = tap
        self._rng = random.Random(seed)
        self.faults = FaultInjector(self, self._rng)
        self.packets_sent = 0
        #: bytes the host sent at a rate the device does not hear (noise to its UART)
        self.noise_bytes_in = 0
        self.exception: BaseException | None = None
        self._next_due = 0.0
        self._last_sent = 0.0
        self._last_start = 0.0
        self._line_free = 0.0
        self._heard = 0.0  # when the host's last byte finished arriving (its line time)
        self._line: Line | None = None
        self._line_factory: Callable[[], Line] | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._calls: queue.Queue[tuple[Callable[[], object], threading.Event]] = queue.Queue()
        self._wake_r, self._wake_w = os.pipe()
        self._lock = threading.Lock()
        self._closed = False

    # ------------------------------------------------------- the device's face
    @property
    def source(self) -> JointSource:
        return self.device.source

    @source.setter
    def source(self, source: JointSource) -> None:
        """Swap the joints' source (a test's faster motion); the device samples it next."""
        self.device.source = source

    @property
    def identity(self) -> dict[str, str]:
        return self.device.identity

    @property
    def dh05(self) -> DH05Block:
        return self.device.dh05

    @property
    def counts_per_rev(self) -> tuple[int, ...]:
        return self.device.counts_per_rev

    @property
    def baudrate(self) -> int:
        """The rate the device paces at now (the host's, once it has locked on)."""
        return self.device.baudrate

    @property
    def _conn(self) -> P.Connection:
        return self.device.conn

    # ------------------------------------------------------------------ serving
    def serve_pty(self, link: str | None = None) -> str:
        """Serve on a new pseudo-terminal; returns the slave path (or ``link``, kept current)."""
        self._start(lambda: PtyLine(link))
        assert isinstance(self._line, PtyLine)
        return self._line.path

    def serve_memory(self, *, baudrate: int = 115200) -> MemoryTransport:
        """Serve on an in-memory line; returns the host's end, unopened (``Arm(transport=…)``).

        ``baudrate`` is the rate the host's end opens at (the rate an ``Arm``
        signs on at is its own: it sets the transport's before opening).
        """
        line = MemoryLine()
        self._start(lambda: MemoryDeviceEnd(line))
        return MemoryTransport(line, baudrate=baudrate)

    def serve_tcp(self, host: str = "127.0.0.1", port: int = 0) -> tuple[str, int]:
        """Serve on a TCP port (``socket://host:port`` for pyserial); returns (host, port)."""
        first = TcpLine(host, port)
        bound = (first.host, first.port)
        lines = iter([first])
        self._start(lambda: next(lines, None) or TcpLine(*bound))
        return bound

    @property
    def address(self) -> str | None:
        """The path or URL a host opens right now (None while unplugged)."""
        line = self._line
        return None if line is None else line.address

    def _start(self, factory: Callable[[], Line]) -> None:
        if self._thread is not None:
            raise RuntimeError("an Emulator serves one line; make another for a second one")
        self._line_factory = factory
        self._line = factory()
        self._thread = threading.Thread(target=self._run, name="idcmm-emulator", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop serving and close the line; idempotent, joins the thread."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stopping.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._line is not None:
            self._line.close()
            self._line = None
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> Emulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")

    def submit(self, action: Callable[[], object], what: str) -> None:
        """Run ``action`` on the emulator's thread (between two turns of its loop); wait for it."""
        if self._thread is None or not self._thread.is_alive():
            raise RuntimeError("the emulator is not serving")
        done = threading.Event()
        self._calls.put((action, done))
        self._wake()
        if not done.wait(5.0):
            raise RuntimeError(f"the emulator did not carry out {what!r}")

    # --------------------------------------------------------------------- loop
    def _run(self) -> None:
        try:
            while not self._stopping.is_set():
                self._run_calls()
                line = self._line
                fds: list[Any] = [self._wake_r]
                if line is not None:
                    fds += line.read_fds()
                r, _, _ = select.select(fds, [], [], self._wait_time())
                for fd in r:
                    if fd == self._wake_r:
                        os.read(self._wake_r, 512)
                    elif line is not None and line is self._line:
                        data = line.on_readable(fd)
                        if data:
                            self._on_input(data)
                self._stream_step()
        except BaseException as exc:  # kept for the owner, like python-can's notifier
            if not self._stopping.is_set():
                self.exception = exc
                log.exception("emulator thread failed")

    def _run_calls(self) -> None:
        while True:
            try:
                action, done = self._calls.get_nowait()
            except queue.Empty:
                return
            try:
                action()
            finally:
                done.set()

    # ------------------------------------------- what faults do (emulator thread)
    def unplug_line(self) -> None:
        """Close the line (the pty and its link, or the TCP port, vanish)."""
        if self._line is not None:
            self._line.close()
            self._line = None

    def replug_line(self) -> None:
        """A new line where the old one was (a new pty behind the same link)."""
        if self._line is None and self._line_factory is not None:
            self._line = self._line_factory()

    def power_cycle(self) -> None:
        """The device loses power and comes back (see :meth:`Device.power_cycle`)."""
        self.device.power_cycle(time.monotonic())

    def _stalled(self) -> bool:
        return self.faults.stalled(time.monotonic())

    def _wait_time(self) -> float:
        if self.device.stream is None:
            return 0.5
        return max(0.0, self._next_due - time.monotonic())

    # ------------------------------------------------------------------- output
    def send(self, data: bytes, before_write: Callable[[float], None] | None = None) -> float:
        """Write ``data`` when the line would have finished sending it (10 bits a byte).

        Returns the monotonic time taken just before the write: the moment the
        last byte is on the wire, never later than a reader can see it.
        ``before_write(t)`` runs between that moment and the write (the journal,
        so a reader never sees a packet before its record exists).
        """
        now = time.monotonic()
        # A UART sends back to back: a start a little late (sleep overshoot) is
        # taken from where the line fell free, so the average rate stays exact.
        start = self._line_free if self._line_free >= now - _CATCH_UP else now
        # ... and a reply cannot start before the request's last byte has arrived.
        start = max(start, self._heard)
        done = start + len(data) * 10.0 / self.baudrate
        if done > now:
            time.sleep(done - now)
        self._line_free = done
        data = self.faults.damage(data)
        line = self._line
        if line is not None and not self.device.hears(line.host_baud()):
            # the host's UART at another rate: what arrives there is noise
            data = bytes(self._rng.randrange(256) for _ in data)
        t_written = time.monotonic()
        if before_write is not None:
            before_write(t_written)
        if self._line is not None and data:
            self._line.write(data)
            if self.tap is not None:
                self.tap("<", data)
        return t_written

    def _emit(self, outputs: list[Output]) -> None:
        """Put the device's outputs on the line, in order."""
        for out in outputs:
            if isinstance(out, Packet):
                self._emit_packet(out)
            elif isinstance(out, BaudChange):
                self.device.baudrate = out.baud
            else:
                self.send(out)

    def _emit_packet(self, pkt: Packet) -> None:
        journal = self.journal
        record = None
        if journal is not None:

            def record(t_written: float) -> None:
                journal(PacketRecord(t_written, pkt.counts, pkt.joint_deg, pkt.buttons, pkt.data))

        self._last_sent = self.send(pkt.data, record)
        self.packets_sent += 1
        self._last_start = pkt.t

    def _stream_step(self) -> None:
        device = self.device
        rm = device.stream
        if rm is None or self._stalled():
            if rm is not None:
                self._next_due = time.monotonic() + CHANGE_POLL
            return
        now = time.monotonic()
        if now < self._next_due:
            return
        delay = rm.delay / 1000.0
        pkt = device.packet(rm.command, now) if rm.fixed_rate else device.changed_packet(now)
        if pkt is None:
            self._next_due = now + CHANGE_POLL
            return
        self._emit_packet(pkt)
        self._next_due = max(self._line_free, self._last_start + delay)

    # -------------------------------------------------------------------- input
    def _on_input(self, data: bytes) -> None:
        if self.tap is not None:
            self.tap(">", data)
        if self._stalled():
            return
        line = self._line
        device = self.device
        host_baud = line.host_baud() if line is not None else None
        if not device.hears(host_baud):
            self.noise_bytes_in += len(data)  # locked at another rate, or one it cannot lock to
            return
        # The host's bytes take line time too: they were written about now, so
        # the last one is in when the line has carried them all (10 bits each).
        self._heard = max(time.monotonic(), self._heard) + len(data) * 10.0 / self.baudrate
        conn = device.conn
        conn.receive_data(data)
        while True:
            ev = conn.next_event()
            if not isinstance(ev, P.Event):  # NEED_DATA
                return
            now = time.monotonic()
            self._emit(device.answer(ev, now, host_baud))
            if isinstance(ev, P.ReportMotion) and device.stream is ev:
                self._next_due = now  # the stream's first packet is due at once


__all__ = ["DEFAULT_COUNTS_PER_REV", "DEFAULT_IDENTITY", "Emulator", "PacketRecord"]
