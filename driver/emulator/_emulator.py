"""A MicroScribe emulator: the device side of the codec on a real pty or TCP port.

The emulator behaves as the facts sheet says a real arm behaves
(``shared/protocol/HCI.md``): it locks onto the baud after a few ``IMMC``
attempts after power-up, answers ``BEGIN`` with ``MSCR\\0``, every config
command, standard packets for every command byte, REPORT_MOTION with delay and
thresholds, 14-bit counts with winding and pedal bits. A config code past
0xD3 gets no answer (it still ends a stream, as any command does). EEPROM
writes (the password commands) are acknowledged but not applied: the SDK no
longer allows them either.

It knows no kinematics. Joint angles and buttons come from a *joint source*
(``sample(t) -> (five θ in degrees, buttons)``); the emulator turns them into
counts, ``round(θ/360·cpr)`` wrapped to 14 bits. Output is paced at 10 bits per
byte at the current baud rate, so rates and latencies measured against it are
those of a real line; every standard packet is journalled with the monotonic
time its last byte was written.

One thread serves one line. A pseudo-terminal line keeps its own slave
descriptor open so the pty survives the host closing and reopening it, and can
keep a symlink (``link``) to the current slave so that unplug/replug keeps one
stable path, like ``/dev/microscribe``. Faults (:class:`FaultInjector`) are
applied on the device's output, except a stall, which also swallows input.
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
from ..params import DAN_3DX_BLOCK, DH05Block
from ..protocol import (
    Begin,
    ConfigRequest,
    Echo,
    EndSession,
    Event,
    ExtParams,
    HomeRef,
    InsertMarker,
    MarkerEcho,
    Maxes,
    MotionStarted,
    ParamBlock,
    PasswordArguments,
    PasswordReply,
    PasswordSubmitted,
    ProductId,
    ReportMotion,
    SetBaud,
    SignOnAttempt,
    SignOnEcho,
    StandardPacket,
    StandardRequest,
    StringReply,
    UnknownCommand,
)
from ._faults import FaultInjector
from ._lines import PtyLine, TcpLine
from ._sources import JointSource

log = logging.getLogger(__name__)

#: The 3DX that DAN captured (facts sheet §6).
DEFAULT_IDENTITY: dict[str, str] = {
    "product_name": "MicroScribe3D",
    "product_id": "MSCR",
    "model_name": "DX",
    "serial": "40937",
    "comment": "Standard+Beta",
    "param_format": "Format DH0.5",
    "version": "HCI 2.0",
}
DEFAULT_COUNTS_PER_REV = (16384, 16384, 8192, 4096, 4096)
#: What the unused sixth encoder field (stylus roll) always reads on a 3DX.
ANGLE5_CONSTANT = 8416
TIMER_HZ = 900.0  # one tick is about 1.111 ms
SUPPORTED_BUTTONS = 0x03
#: IMMC attempts needed after power-up or a baud change ("3 to 6" in the SDK's notes).
AUTOBAUD_ATTEMPTS = 3
#: How often a change-triggered stream looks at the source.
CHANGE_POLL = 0.002
_CATCH_UP = 0.003

_STRING_FIELDS = {
    P.GET_PROD_NAME: "product_name",
    P.GET_PROD_ID: "product_id",
    P.GET_MODEL_NAME: "model_name",
    P.GET_SERNUM: "serial",
    P.GET_COMMENT: "comment",
    P.GET_PRM_FORMAT: "param_format",
    P.GET_VERSION: "version",
}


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
    """An arm on a pseudo-terminal or a TCP port, serving counts from a joint source."""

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
        tap: Callable[[str, bytes], None] | None = None,
    ) -> None:
        if len(counts_per_rev) != 5 or any(c <= 0 or c > 16384 for c in counts_per_rev):
            raise ValueError(f"counts_per_rev must be 5 values in 1…16384, got {counts_per_rev}")
        if baudrate not in P.AUTOBAUD_RATES:
            raise ValueError(f"baudrate must be one of {P.AUTOBAUD_RATES}, got {baudrate}")
        ident = dict(DEFAULT_IDENTITY)
        if identity:
            unknown = set(identity) - set(ident)
            if unknown:
                raise ValueError(
                    f"unknown identity fields {sorted(unknown)}; known: {sorted(ident)}"
                )
            ident.update(identity)
        self.source = source
        self.identity = ident
        self.dh05 = dh05 if dh05 is not None else DAN_3DX_BLOCK
        self.counts_per_rev = tuple(int(c) for c in counts_per_rev)
        self.default_baudrate = baudrate
        self.baudrate = baudrate
        self.journal = journal
        #: Sees every byte on the line: ``tap(">", host bytes)``, ``tap("<", device bytes)``.
        self.tap = tap
        self.autobaud_attempts = autobaud_attempts
        self.faults = FaultInjector(self)
        self.packets_sent = 0
        self.exception: BaseException | None = None
        self._rng = random.Random(seed)
        self._conn = P.Connection(P.DEVICE)
        self._attempts_needed = autobaud_attempts
        self._attempts = 0
        self._stream: ReportMotion | None = None
        self._next_due = 0.0
        self._last_sent = 0.0
        self._last_start = 0.0
        self._last_counts: tuple[int, ...] = ()
        self._last_buttons = 0
        self._t0 = time.monotonic()
        self._line_free = 0.0
        self._heard = 0.0  # when the host's last byte finished arriving (its line time)
        self._line: PtyLine | TcpLine | None = None
        self._line_factory: Callable[[], PtyLine | TcpLine] | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._calls: queue.Queue[tuple[str, tuple[Any, ...], threading.Event]] = queue.Queue()
        self._wake_r, self._wake_w = os.pipe()
        self._lock = threading.Lock()
        self._closed = False

    # ------------------------------------------------------------------ serving
    def serve_pty(self, link: str | None = None) -> str:
        """Serve on a new pseudo-terminal; returns the slave path (or ``link``, kept current)."""
        self._start(lambda: PtyLine(link))
        assert self._line is not None
        return self._line.path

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

    def _start(self, factory: Callable[[], PtyLine | TcpLine]) -> None:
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

    def _call(self, name: str, *args: Any) -> None:
        if self._thread is None or not self._thread.is_alive():
            raise RuntimeError("the emulator is not serving")
        done = threading.Event()
        self._calls.put((name, args, done))
        self._wake()
        if not done.wait(5.0):
            raise RuntimeError(f"the emulator did not carry out {name!r}")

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
                name, args, done = self._calls.get_nowait()
            except queue.Empty:
                return
            try:
                getattr(self, f"_do_{name}")(*args)
            finally:
                done.set()

    def _do_garbage(self, n: int) -> None:
        self._send(bytes(self._rng.randrange(256) for _ in range(n)))

    def _do_write(self, data: bytes) -> None:
        self._send(data)

    def _do_unplug(self) -> None:
        if self._line is not None:
            self._line.close()
            self._line = None

    def _do_replug(self) -> None:
        if self._line is None and self._line_factory is not None:
            self._line = self._line_factory()

    def _do_power_cycle(self) -> None:
        self._conn.start_signon()
        self._stream = None
        self._attempts = 0
        self._attempts_needed = self.autobaud_attempts
        self.baudrate = self.default_baudrate
        self._t0 = time.monotonic()

    def _stalled(self) -> bool:
        return time.monotonic() < self.faults.stall_until

    def _wait_time(self) -> float:
        if self._stream is None:
            return 0.5
        return max(0.0, self._next_due - time.monotonic())

    # ------------------------------------------------------------------- output
    def _send(self, data: bytes, before_write: Callable[[float], None] | None = None) -> float:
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
        f = self.faults
        if f.drop_rate or f.corrupt_rate:
            out = bytearray()
            rnd = self._rng.random
            for b in data:
                if f.drop_rate and rnd() < f.drop_rate:
                    continue
                if f.corrupt_rate and rnd() < f.corrupt_rate:
                    b ^= 1 << self._rng.randrange(8)
                out.append(b)
            data = bytes(out)
        t_written = time.monotonic()
        if before_write is not None:
            before_write(t_written)
        if self._line is not None and data:
            self._line.write(data)
            if self.tap is not None:
                self.tap("<", data)
        return t_written

    def _counts(self, joint_deg: Sequence[float], n_enc: int) -> list[int]:
        counts = [
            round(joint_deg[i] / 360.0 * cpr) & 0x3FFF for i, cpr in enumerate(self.counts_per_rev)
        ]
        if n_enc >= 6:
            counts.append(ANGLE5_CONSTANT)
        if n_enc >= 7:
            counts.append(0)  # the rotary table is not fitted
        return counts[:n_enc]

    def _packet(self, command: int, sample: tuple[Sequence[float], int] | None = None) -> None:
        t = time.monotonic()
        joint_deg, buttons = sample if sample is not None else self.source.sample(t)
        _, has_timer, n_an, _, n_enc = P.LAYOUTS[command & 0x3F]
        counts = self._counts(joint_deg, max(n_enc, 5))
        timer = int((t - self._t0) * TIMER_HZ) & 0x3FFF if has_timer else None
        data = self._conn.send(
            StandardPacket(command, buttons & 0x7F, timer, (0,) * n_an, tuple(counts[:n_enc]))
        )
        journal = self.journal
        record = None
        if journal is not None:
            sent = (tuple(counts[:n_enc]), tuple(float(x) for x in joint_deg), buttons & 0x7F)

            def record(t_written: float) -> None:
                journal(PacketRecord(t_written, *sent, data))

        self._last_sent = self._send(data, record)
        self.packets_sent += 1
        self._last_start = t
        self._last_counts = tuple(counts)
        self._last_buttons = buttons

    def _stream_step(self) -> None:
        rm = self._stream
        if rm is None or self._stalled():
            if rm is not None:
                self._next_due = time.monotonic() + CHANGE_POLL
            return
        now = time.monotonic()
        if now < self._next_due:
            return
        delay = rm.delay / 1000.0
        if rm.fixed_rate:
            self._packet(rm.command)
            self._next_due = max(self._line_free, self._last_start + delay)
            return
        sample = self.source.sample(now)
        counts = self._counts(sample[0], 5)
        changed = (sample[1] ^ self._last_buttons) & rm.button_mask
        if not changed:
            for i, th in enumerate(rm.encoder_thresholds[:5]):
                if th and i < len(self._last_counts):
                    d = (counts[i] - self._last_counts[i]) % 0x4000
                    if min(d, 0x4000 - d) >= th:
                        changed = 1
                        break
        if changed:
            self._packet(rm.command, sample)
            self._next_due = max(self._line_free, self._last_start + delay)
        else:
            self._next_due = now + max(CHANGE_POLL, 0.0)

    # -------------------------------------------------------------------- input
    def _on_input(self, data: bytes) -> None:
        if self.tap is not None:
            self.tap(">", data)
        if self._stalled():
            return
        # The host's bytes take line time too: they were written about now, so
        # the last one is in when the line has carried them all (10 bits each).
        self._heard = max(time.monotonic(), self._heard) + len(data) * 10.0 / self.baudrate
        conn = self._conn
        conn.receive_data(data)
        while True:
            ev = conn.next_event()
            if ev is P.NEED_DATA:
                return
            self._handle(ev)

    def _handle(self, ev: Event) -> None:
        if not isinstance(ev, SignOnAttempt | Begin | PasswordSubmitted | PasswordArguments):
            self._stream = None  # any new command ends a stream
        if isinstance(ev, SignOnAttempt):
            host = self._line.host_baud() if self._line is not None else None
            if host is not None and host < P.AUTOBAUD_RATES[0]:
                # the arm's autobaud knows nothing below 9600: it hears noise, says nothing
                log.debug("emulator: IMMC at %d baud ignored (9600 at least)", host)
                return
            self._attempts += 1
            if self._attempts >= self._attempts_needed:
                if host is not None:
                    self.baudrate = host
                self._send(self._conn.send(SignOnEcho()))
                self._attempts = 0
                self._attempts_needed = 1  # locked at this rate until power-off
        elif isinstance(ev, Begin):
            self._send(self._conn.send(ProductId(self.identity["product_id"])))
        elif isinstance(ev, StandardRequest):
            self._packet(ev.command)
        elif isinstance(ev, ConfigRequest):
            self._config(ev.command)
        elif isinstance(ev, ReportMotion):
            if ev.command & P.CONFIG_BIT:
                log.debug("emulator: REPORT_MOTION with config byte 0x%02X ignored", ev.command)
                return
            self._send(self._conn.send(MotionStarted(ev.command)))
            self._stream = ev
            # changes count from the registers as they are when the command arrives
            now = time.monotonic()
            joint_deg, buttons = self.source.sample(now)
            self._last_counts = tuple(self._counts(joint_deg, 5))
            self._last_buttons = buttons
            self._next_due = now
        elif isinstance(ev, InsertMarker):
            self._send(self._conn.send(MarkerEcho(ev.marker)))
        elif isinstance(ev, SetBaud):
            self._send(self._conn.send(Echo(P.SET_BAUD)))
            self.baudrate = P.BAUD_CODES[ev.code & 0x37]
            log.info("emulator: SET_BAUD 0x%02X, now %d baud", ev.code, self.baudrate)
        elif isinstance(ev, EndSession):
            if self._conn.state is P.State.ENDING:  # a session's end is echoed; a sign-on's not
                self._send(self._conn.send(Echo(P.END_SESSION)))
        elif isinstance(ev, PasswordSubmitted):
            ok = ev.password.decode("latin-1") == self.identity["serial"]
            self._send(self._conn.send(PasswordReply(ev.command, ok)))
        elif isinstance(ev, PasswordArguments):
            log.info("emulator: 0x%02X arguments ignored (EEPROM is write-protected)", ev.command)
        elif isinstance(ev, UnknownCommand):
            log.debug("emulator: unknown command 0x%02X ignored", ev.command)

    def _config(self, cmd: int) -> None:
        field = _STRING_FIELDS.get(cmd)
        reply: Event
        if field is not None:
            reply = StringReply(cmd, self.identity[field])
        elif cmd == P.GET_MAXES:
            encoder_max = (*(c - 1 for c in self.counts_per_rev), 0)
            reply = Maxes(SUPPORTED_BUTTONS, 0x3FFF, (0,) * 8, 0, encoder_max)
        elif cmd == P.GET_PARAMS:
            reply = ParamBlock(self.dh05.to_bytes())
        elif cmd == P.GET_EXT_PARAMS:
            if "Beta" not in self.identity["comment"]:
                return  # no extension block: a 3DX without β does not answer
            reply = ExtParams(self.dh05.beta_bytes())
        elif cmd == P.GET_HOME_REF:
            reply = HomeRef((0,) * 6)
        else:  # HOME_POS and the start of a password flow: echo only
            reply = Echo(cmd)
        self._send(self._conn.send(reply))


__all__ = ["DEFAULT_COUNTS_PER_REV", "DEFAULT_IDENTITY", "Emulator", "PacketRecord"]
