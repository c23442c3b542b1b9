"""The arm session: sign-on, identity, parameters, single samples and streaming.

:class:`Arm` sits on the sans-I/O codec (:mod:`.protocol`) and one transport
(:mod:`.transport`: a pyserial port by URL, or one handed in, such as the
in-memory line of :mod:`.memory`); it owns every clock and every timeout. The
sequence follows the facts sheet (``shared/protocol/HCI.md`` §1–4):

1. sign-on (:mod:`.signon`): ``C5 IMMC`` repeated every 15 ms until the echo
   (3 s at most), flush, ``BEGIN``, product id checked against ``MSCR``;
2. identity strings, GET_MAXES (counts per revolution), GET_PARAMS (DH0.5)
   and, when the comment says "Beta", GET_EXT_PARAMS;
3. samples (``0x23``: timer and six encoder fields) or REPORT_MOTION streams,
   handed out as the values of :mod:`.readings`.

Streamed packets pass :class:`~.plausibility.PlausibilityFilter` before they
become readings (HCI packets carry no checksum); refused ones are counted in
``stats.implausible`` by reason. The one I/O the checks need: a packet that
ends the bytes read so far, completed by a later read, waits a few byte times
for the byte after it, so the filter can be told whether it was framed.

Faults come out typed (:mod:`.errors`). An unanswered request is probed once:
a device that answers ``IMMC`` again was power-cycled (:class:`ArmResetError`),
one that stays silent stopped answering (:class:`ArmTimeoutError`). Recovery
is the owner's (the daemon has one policy): :meth:`Arm.close`, :meth:`Arm.open`,
:meth:`Arm.start_stream` with ``arm.stream_settings``.

Lifetime after python-can: a context manager, :meth:`Arm.close` idempotent,
``__del__`` warns about an arm opened and never closed. One thread owns an Arm.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections import deque
from collections.abc import Callable
from types import TracebackType
from typing import Any, TypeVar

from . import protocol as P
from .errors import (
    ArmConnectionError,
    ArmError,
    ArmProtocolError,
    ArmResetError,
    ArmTimeoutError,
    SignOnError,
)
from .plausibility import MAX_JOINT_SPEED_DPS, PlausibilityFilter, Reason
from .protocol import (
    Begin,
    ConfigRequest,
    Echo,
    EndSession,
    Event,
    InsertMarker,
    LocalProtocolError,
    MarkerEcho,
    MotionStarted,
    ProductId,
    ReplyError,
    ReportMotion,
    StandardPacket,
    StandardRequest,
)
from .readings import ArmInfo, ArmStats, ButtonEvent, JointReading
from .signon import (
    PROBE_REPLY_TIMEOUT,
    PRODUCT_ID,
    SIGNON_PAUSE,
    SIGNON_TIMEOUT,
    lock_on,
    probe_reset,
    read_info,
)
from .stream import StreamSettings
from .transport import SerialTransport, Transport

log = logging.getLogger(__name__)
_tuple_new = tuple.__new__
E = TypeVar("E", bound=Event)

#: After END_SESSION and after SET_BAUD, before the line is touched again (the SDK's END_PAUSE).
END_PAUSE = 0.015
#: The sample command: timer and six encoder fields (a 5-DOF arm reports six).
SAMPLE_COMMAND = 0x23
#: A packet that ends the bytes read so far, and was completed by a later read,
#: waits this many byte times for the byte after it (87 µs a byte at 115200 baud).
FRAMING_WAIT_BYTES = 4


class Arm:
    """A MicroScribe-style arm on a serial line named by URL, or on a transport handed in.

    ``transport`` replaces the pyserial port the URL would open (``url`` then
    defaults to the transport's); it is opened at ``baudrate`` on every
    :meth:`open`. ``timeout`` bounds every reply; sign-on has its own bound
    (``signon_timeout``, 3 s as in the SDK). ``plausibility`` checks streamed
    packets (module docstring), with joints limited to ``max_joint_speed_dps``.
    """

    _is_shutdown = True  # flips in open(); __del__ looks at it

    def __init__(
        self,
        url: str | None = None,
        *,
        transport: Transport | None = None,
        baudrate: int = 115200,
        timeout: float = 1.0,
        signon_timeout: float = SIGNON_TIMEOUT,
        plausibility: bool = True,
        max_joint_speed_dps: float = MAX_JOINT_SPEED_DPS,
    ) -> None:
        if url is None:
            if transport is None:
                raise ValueError("an Arm needs a url or a transport")
            url = transport.url
        if baudrate not in P.AUTOBAUD_RATES:
            raise ValueError(f"baudrate must be one of {P.AUTOBAUD_RATES}, got {baudrate}")
        if timeout <= 0 or signon_timeout <= 0:
            raise ValueError("timeout and signon_timeout must be positive")
        if not max_joint_speed_dps > 0:
            raise ValueError(f"max_joint_speed_dps must be positive, got {max_joint_speed_dps}")
        #: check streamed packets (switch off to publish every well-formed packet)
        self.plausibility = plausibility
        self.max_joint_speed_dps = float(max_joint_speed_dps)
        self.url = url
        self.baudrate = baudrate
        self.timeout = timeout
        self.signon_timeout = signon_timeout
        self.info: ArmInfo | None = None
        self.stats = ArmStats()
        self._given = transport  # None: a SerialTransport of the URL, made at each open()
        self._transport: Transport | None = None  # the open one
        self._conn = P.Connection(P.HOST)
        self._errors_before = 0  # decode errors of earlier connections
        self._pending: deque[JointReading | ButtonEvent] = deque()
        self._stream: StreamSettings | None = None
        self._header = 0  # the streamed packets' header byte
        self._last_packet = 0.0
        self._rx_time = 0.0
        self._buttons = 0
        self._seq = 0
        self._marker = 0
        self._angle: tuple[tuple[int, float], ...] = ((0, 0.0),) * 5
        self._fed_onto = 0  # bytes already buffered when the last read arrived
        self._filter: PlausibilityFilter | None = None  # made at sign-on, from GET_MAXES

    # ------------------------------------------------------------------ lifetime
    def __enter__(self) -> Arm:
        if self._transport is None:
            self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:
        if not self._is_shutdown:
            warnings.warn(f"{self!r} was not properly closed", ResourceWarning, stacklevel=1)
            self.close()

    def __repr__(self) -> str:
        return f"Arm({self.url!r}, baudrate={self.baudrate})"

    @property
    def streaming(self) -> bool:
        return self._stream is not None

    @property
    def stream_settings(self) -> StreamSettings | None:
        """The stream running now (``None``: none)."""
        return self._stream

    def open(self) -> ArmInfo:
        """Open the port, sign on and read the arm's identity and parameters."""
        if self._transport is not None:
            raise ArmError(f"{self!r} is already open")
        self._is_shutdown = False
        try:
            return self._open_session()
        except BaseException:
            self._close_port()
            self._is_shutdown = True
            raise

    def _open_session(self) -> ArmInfo:
        self._errors_before += self._conn.decode_errors
        self._conn = P.Connection(P.HOST)
        tr = self._given or SerialTransport(self.url, baudrate=self.baudrate)
        tr.baudrate = self.baudrate  # a transport handed in opens at the arm's rate too
        tr.open()
        self._transport = tr
        self._signon()
        info = read_info(self._request, self.url)
        if self.info is not None and info.serial != self.info.serial:
            log.warning("%s: serial changed from %s to %s", self.url, self.info.serial, info.serial)
        self.info = info
        cpr = info.counts_per_rev
        self._angle = tuple(
            (cpr[i] - 1, 360.0 / cpr[i]) if i < len(cpr) and cpr[i] else (0, 0.0) for i in range(5)
        )
        self._make_filter()
        what = (info.product_name, info.model_name, info.serial, info.version, list(cpr))
        log.info("%s: %s %s serial %s (%s), counts/rev %s", self.url, *what)
        return info

    def _make_filter(self) -> None:
        info = self.info
        assert info is not None
        self._filter = PlausibilityFilter(
            info.counts_per_rev,
            supported_buttons=info.supported_buttons,  # no mask reported: any button
            baudrate=self.baudrate,
            max_joint_speed_dps=self.max_joint_speed_dps,
        )

    def close(self) -> None:
        """Stop streaming, END_SESSION, close the port; idempotent, never raises."""
        if self._transport is not None and self._transport.is_open:
            try:
                self._transport.write(self._conn.send(EndSession()))
                time.sleep(END_PAUSE)
            except (ArmError, LocalProtocolError) as exc:
                log.debug("%s: END_SESSION not sent: %s", self.url, exc)
        self._close_port()
        self._stream = None
        self._is_shutdown = True

    def _close_port(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        self._pending.clear()

    # ------------------------------------------------------------------ sign-on
    def _signon(self) -> None:
        tr, conn = self._require(), self._conn
        tr.flush_input()
        heard = bytearray()
        until = time.monotonic() + self.signon_timeout
        locked, attempts = lock_on(tr, conn, until, self.stats, heard)
        if not locked:
            got = heard.hex(" ") if heard else "nothing"
            raise SignOnError(
                f"{self.url}: no IMMC echo at {self.baudrate} baud after {attempts} "
                f"attempts in {self.signon_timeout:.1f} s; expected 49 4d 4d 43, received {got}"
            )
        log.debug("%s: IMMC echo after %d attempts", self.url, attempts)
        time.sleep(SIGNON_PAUSE)
        tr.flush_input()
        conn.clear()
        tr.write(conn.send(Begin()))
        try:
            ev = self._await((ProductId,), "the product id after BEGIN", probe=False)
        except ArmTimeoutError as exc:
            raise SignOnError(
                f"{self.url}: no product id within {self.timeout} s after BEGIN; "
                f"expected {PRODUCT_ID!r} and a NUL"
            ) from exc
        except ArmProtocolError as exc:
            raise SignOnError(f"{self.url}: {exc}; expected {PRODUCT_ID!r}") from exc
        assert isinstance(ev, ProductId)
        if ev.text != PRODUCT_ID:
            raise SignOnError(
                f"{self.url}: expected product id {PRODUCT_ID!r}, got {ev.text!r} "
                "(another Immersion product?)"
            )

    # ------------------------------------------------------------------ requests
    def _require(self) -> Transport:
        if self._transport is None:
            raise ArmConnectionError(f"{self!r} is not open")
        return self._transport

    def _feed(self, max_wait: float) -> bool:
        """Read once (up to ``max_wait`` s) into the codec; True if bytes arrived.

        Everything per chunk rather than per packet happens here: the read
        time that stamps every packet the chunk completes, the byte and
        decode-error counters.
        """
        conn = self._conn
        stats = self.stats
        # what the readers skipped in the bytes before: counted before waiting again
        stats.decode_errors = self._errors_before + conn.decode_errors
        self._fed_onto = conn.buffered
        data = self._require().read(max_wait)
        if not data:
            return False
        self._rx_time = time.monotonic()
        stats.bytes_in += len(data)
        conn.receive_data(data)  # may drop bytes past the buffer cap: counted next time
        return True

    def _sync_errors(self) -> None:
        self.stats.decode_errors = self._errors_before + self._conn.decode_errors

    def _await(self, kinds: tuple[type[Event], ...], what: str, *, probe: bool = True) -> Event:
        """The next event of one of ``kinds``."""
        return self._wait_for(lambda ev: isinstance(ev, kinds), what, probe=probe)

    def _wait_for(
        self,
        match: Callable[[Event], bool],
        what: str,
        *,
        probe: bool = True,
        timeout: float | None = None,
    ) -> Event:
        """The next event ``match`` accepts; stray packets are dropped, errors raised.

        After ``timeout`` (the arm's by default) the expected replies are
        abandoned and the silence is explained (:meth:`_silence_error`).
        """
        conn = self._conn
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            ev = conn.next_event()
            if not isinstance(ev, Event):  # NEED_DATA
                left = deadline - time.monotonic()
                if left <= 0:
                    conn.abandon()
                    self._sync_errors()
                    raise self._silence_error(what, probe)
                self._feed(left)
                continue
            if match(ev):
                self._sync_errors()
                return ev
            if isinstance(ev, ReplyError):
                self._sync_errors()
                raise ArmProtocolError(
                    f"{self.url}: {what} is malformed: {ev.reason} (bytes {ev.data.hex(' ')})"
                )
            if isinstance(ev, StandardPacket):
                self._buttons = ev.buttons

    def _request(self, request: Event, kind: type[E], what: str) -> E:
        self._require().write(self._conn.send(request))
        ev = self._await((kind,), what)
        assert isinstance(ev, kind)
        return ev

    def _silence_error(self, what: str, probe: bool) -> ArmError:
        """Why the device did not answer: power-cycled, or just silent."""
        msg = f"{self.url}: no {what} within {self.timeout} s"
        if probe:
            try:
                reply_wait = min(self.timeout, PROBE_REPLY_TIMEOUT)
                if probe_reset(self._require(), self._conn, self.stats, reply_wait):
                    return ArmResetError(
                        f"{msg}; the device answers IMMC again: it was reset (power-cycled)"
                    )
            except ArmConnectionError as exc:
                return exc
        return ArmTimeoutError(f"{msg}; the device stopped answering")

    # ------------------------------------------------------------------ commands
    def home(self) -> None:
        """HOME_POS: reload the home counts. Only while the arm sits in its home pose."""
        self._not_streaming("home()")
        self._request(ConfigRequest(P.HOME_POS), Echo, "the HOME_POS echo")

    def change_baud(self, baudrate: int) -> None:
        """SET_BAUD: the device echoes at the old rate, then both ends switch.

        The echo alone is what the manual says the arm sends; the SDK's tables
        count one byte after it. Whatever follows the echo at the old rate is
        dropped with the switch (the SDK reopens its port), so both are accepted.
        """
        self._not_streaming("change_baud()")
        self._request(P.set_baud_event(baudrate), Echo, "the SET_BAUD echo")
        time.sleep(END_PAUSE)
        tr = self._require()
        tr.set_baudrate(baudrate)
        tr.flush_input()
        self._conn.clear()
        self.baudrate = baudrate
        self._make_filter()  # a packet's wire time changed

    def insert_marker(self, marker: int) -> None:
        """INSERT_MARKER: a round trip that proves the line is alive (ends a stream)."""
        self._stream = None
        self._request(InsertMarker(marker), MarkerEcho, f"the echo of marker {marker}")

    def _not_streaming(self, what: str) -> None:
        if self._stream is not None:
            raise ArmError(f"{what} while streaming; call stop_stream() first")

    def read(self, timeout: float | None = None) -> JointReading:
        """One sample (timer and six encoder fields)."""
        self._not_streaming("read()")
        tr, conn = self._require(), self._conn
        tr.write(conn.send(StandardRequest(SAMPLE_COMMAND | P.PACKET_MARKER)))
        header = SAMPLE_COMMAND | P.PACKET_MARKER
        ev = self._wait_for(
            lambda e: type(e) is StandardPacket and e.command == header,
            "sample packet",
            timeout=timeout,
        )
        assert isinstance(ev, StandardPacket)
        reading = self._reading(ev)
        self._buttons = ev.buttons
        return reading

    # ----------------------------------------------------------------- streaming
    def start_stream(self, settings: StreamSettings | None = None, **fields: Any) -> None:
        """REPORT_MOTION with ``settings`` (or :class:`StreamSettings` of ``fields``).

        ``start_stream()`` streams at a fixed rate at line speed with the timer;
        ``start_stream(min_change_counts=50)`` on change (see :class:`StreamSettings`).
        """
        if settings is None:
            settings = StreamSettings(**fields)
        elif fields:
            raise TypeError("start_stream() takes StreamSettings or its fields, not both")
        if self._stream is not None:
            self.stop_stream()
        n = settings.min_change_counts
        request = ReportMotion.of(
            delay=settings.delay_ms,
            command=settings.command,
            button_mask=0 if settings.fixed_rate else settings.button_mask,
            encoder_thresholds=(n,) * 5 + (0,),
        )
        self._request(request, MotionStarted, "the REPORT_MOTION echo")
        self._stream = settings
        self._header = settings.command | P.PACKET_MARKER
        self._last_packet = time.monotonic()
        if self._filter is not None:
            self._filter.reset()

    def stop_stream(self) -> None:
        """Cancel streaming the SDK's way (a 0x00 request) and drop packets in flight."""
        if self._stream is None:
            return
        self._stream = None
        self._pending.clear()
        tr, conn = self._require(), self._conn
        tr.write(conn.send(StandardRequest(P.PACKET_MARKER)))
        self._wait_for(
            lambda e: type(e) is StandardPacket and e.command == P.PACKET_MARKER,
            "reply to the stream cancel (0x00)",
        )

    def next_event(self, timeout: float | None) -> JointReading | ButtonEvent | None:
        """The next reading or pedal event of the stream; ``None`` after ``timeout`` s.

        A fixed-rate stream that stays silent for the arm's ``timeout`` raises
        (:class:`ArmTimeoutError` or :class:`ArmResetError`); a change-triggered
        stream is silent by design, so after twice that the driver checks the
        line with a marker round trip and restarts the stream.
        """
        pending = self._pending
        if pending:
            return pending.popleft()
        stream = self._stream
        if stream is None:
            raise ArmError("next_event() without start_stream()")
        conn = self._conn
        header = self._header
        check = self._filter.check if self.plausibility and self._filter is not None else None
        limit = self.timeout if stream.fixed_rate else 2.0 * self.timeout
        mono, need_data, marker = time.monotonic, P.NEED_DATA, P.PACKET_MARKER
        deadline = None if timeout is None else mono() + timeout
        while True:
            ev = conn.next_event()
            if ev is need_data:
                now = mono()
                silent = now - self._last_packet
                if silent > limit:
                    self._stream_silent()
                    continue
                wait = limit - silent
                if deadline is not None:
                    left = deadline - now
                    if left <= 0:
                        if self._feed(0.0):  # timeout 0 still takes what has arrived
                            continue
                        self._sync_errors()
                        return None
                    if left < wait:
                        wait = left
                self._feed(wait)
                continue
            if type(ev) is StandardPacket and ev.command == header:
                self._last_packet = t = self._rx_time
                if check is not None:
                    nxt = conn.peek()  # the byte after the packet, framed if a header
                    if nxt is None and self._fed_onto:
                        nxt = self._byte_after()
                    framed = nxt is None or nxt >= marker
                    # the look-ahead: the next packet's timer, when it is here whole already
                    after = None if nxt is None else conn.peek_timer(header)
                    reason = check(header, ev.buttons, ev.timer, ev.encoders, t, framed, after)
                    if reason is not None:
                        self._refuse(ev, reason)
                        continue
                reading = self._reading(ev, t)
                if ev.buttons != self._buttons:
                    events = self._button_events(reading)
                    pending.extend(events[1:])
                    pending.append(reading)
                    return events[0]
                return reading

    def _byte_after(self) -> int | None:
        """The byte after a packet completed by a later read than its start, or None.

        The framing check: a packet whose header lost some payload bytes,
        followed by a packet whose header was lost, decodes padded with the
        second one's payload; the byte after it is then payload, not a header.
        A packet that came whole in one read beginning at its header needs no
        wait (the stream loop asks the connection itself); one completed by a
        later read, with nothing after it yet, waits a few byte times for the
        next byte. None (the end of a burst, a quiet change-triggered stream):
        the packet is accepted as framed.
        """
        self._feed(FRAMING_WAIT_BYTES * 10.0 / self.baudrate)  # stamps what follows
        return self._conn.peek()

    def _refuse(self, ev: StandardPacket, reason: Reason) -> None:
        stats = self.stats
        stats.implausible += 1
        stats.implausible_by[reason] = stats.implausible_by.get(reason, 0) + 1
        log.debug("%s: refused a %s-implausible packet %s", self.url, reason, ev)

    def _stream_silent(self) -> None:
        stream = self._stream
        assert stream is not None
        if stream.fixed_rate:
            self._sync_errors()
            raise self._silence_error("stream packet", True)
        self._marker = (self._marker + 1) & 0x7F
        try:
            self.insert_marker(self._marker)  # raises when the device is gone
        except ArmError:
            self._stream = stream  # still the one wanted: stream_settings says which
            raise
        self.start_stream(stream)

    # ------------------------------------------------------------------ readings
    def _reading(self, ev: StandardPacket, t: float | None = None) -> JointReading:
        self._seq += 1
        self.stats.packets += 1
        c = ev.encoders
        (m0, s0), (m1, s1), (m2, s2), (m3, s3), (m4, s4) = self._angle
        if len(c) < 5:
            raise ArmProtocolError(f"{self.url}: packet has {len(c)} encoder fields, expected 6")
        return _tuple_new(JointReading, (
            self._seq,
            self._rx_time if t is None else t,
            ev.timer,
            c,
            (
                (c[0] & m0) * s0,
                (c[1] & m1) * s1,
                (c[2] & m2) * s2,
                (c[3] & m3) * s3,
                (c[4] & m4) * s4,
            ),
            ev.buttons,
        ))  # fmt: skip

    def _button_events(self, reading: JointReading) -> list[ButtonEvent]:
        old, new = self._buttons, reading.buttons
        self._buttons = new
        changed = old ^ new
        return [
            ButtonEvent(reading.seq, reading.t, bit, bool(new >> bit & 1), new)
            for bit in range(7)
            if changed >> bit & 1
        ]


#: The value types live in :mod:`.readings`; their old home still names them.
__all__ = ["Arm", "ArmInfo", "ArmStats", "ButtonEvent", "JointReading"]
