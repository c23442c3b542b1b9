"""``Connection(our_role)``: the codec's one object, for the driver and the emulator alike.

It never touches a port or a clock (after h11). ``send(event)`` checks the
event against the state machine (:mod:`._state`), moves the state, and returns
the bytes to write; ``receive_data(data)`` only buffers; ``next_event()``
returns the next complete event of the peer, or :data:`NEED_DATA`, and moves
the state for it. The host remembers what each request asks for, because a
config reply is plain 8-bit data that is only recognisable when expected;
that queue is filled from the events sent, never by parsing our own bytes.

The receive buffer is capped (16 KiB): wrong-baud noise that never parses
away drops its oldest bytes (counted) instead of growing without bound.
"""

from __future__ import annotations

from typing import Final

from ._commands import (
    DEFAULT_MAX_BUFFER,
    END_SESSION,
    GET_EXT_PARAMS,
    GET_HOME_REF,
    GET_MAXES,
    GET_PARAMS,
    INSERT_MARKER,
    LAYOUTS,
    PASSWORD_COMMANDS,
    REPORT_MOTION,
    SET_BAUD,
    STRING_COMMANDS,
)
from ._events import (
    ConfigRequest,
    EndSession,
    Event,
    InsertMarker,
    MotionStarted,
    PasswordSubmitted,
    ReportMotion,
    SetBaud,
    StandardPacket,
    StandardRequest,
)
from ._readers import READERS, Kind, ReadState, _NeedData
from ._state import DEVICE, HOST, LocalProtocolError, Role, State, transition
from ._writers import WRITERS

#: Reply kind of each argument-less config command (password commands echo first).
_CONFIG_KIND: Final = {
    **dict.fromkeys(STRING_COMMANDS, Kind.STRING),
    GET_MAXES: Kind.MAXES,
    GET_PARAMS: Kind.PARAMS,
    GET_EXT_PARAMS: Kind.EXT,
    GET_HOME_REF: Kind.HOMEREF,
}
_NO_SESSION: Final = (State.SIGNON, State.LOCKED, State.AWAIT_ID)


class Connection:
    """One end of the HCI line: ``Connection(HOST)`` in the driver, ``Connection(DEVICE)``.

    Counters: ``decode_errors`` (bytes or packets the readers had to skip),
    ``bytes_received``, ``overflow_bytes`` (dropped by the buffer cap).
    ``stream_command`` is the header of the packets a running stream sends.
    The readers work on a :class:`~._readers.ReadState` of their own; this
    object moves the protocol state for the events they return.
    """

    def __init__(self, our_role: Role, *, max_buffer: int = DEFAULT_MAX_BUFFER) -> None:
        if our_role not in (HOST, DEVICE):
            raise ValueError(f"our_role must be HOST or DEVICE, got {our_role!r}")
        self.our_role = our_role
        self.their_role = DEVICE if our_role is HOST else HOST
        self.max_buffer = max_buffer
        self._readers = READERS[self.their_role]
        self.state = State.SIGNON
        self.stream_command: int | None = None
        self.bytes_received = 0
        self.overflow_bytes = 0
        self._rs = rs = ReadState()
        self._expect = rs.expect  # host: (kind, echo, extra); the same deques, never replaced
        self._ready = rs.ready  # a run of packets decoded at once

    @property
    def state(self) -> State:
        """The protocol state both ends share (settable, to start a test mid-session)."""
        return self._state

    @state.setter
    def state(self, state: State) -> None:
        self._state = state
        self._read = self._readers[state]  # looked up once per state, not once per event

    def __repr__(self) -> str:
        return f"Connection({self.our_role.name}, state={self.state.name})"

    @property
    def decode_errors(self) -> int:
        """Bytes or packets the readers skipped, and overflows of the buffer cap."""
        return self._rs.decode_errors

    # ---------------------------------------------------------------- sending
    def send(self, event: Event) -> bytes:
        """The bytes of ``event``; ``LocalProtocolError`` if the state does not allow it."""
        new = transition(self.our_role, self.state, event)
        writer = WRITERS.get(type(event))
        if new is None or writer is None:
            raise LocalProtocolError(
                f"cannot send {event!r} in state {self.state.name} as the {self.our_role.value}"
            )
        if self.our_role is HOST:
            self._expect_reply(event)
        elif isinstance(event, MotionStarted):
            self.stream_command = event.command
        data = writer(event)
        self._enter(new)
        return data

    def _expect_reply(self, ev: Event) -> None:
        ex = self._expect
        if isinstance(ev, StandardRequest):
            ex.append((Kind.PACKET, ev.command, 0))
        elif isinstance(ev, ReportMotion):
            if ev.command & 0x40:
                raise LocalProtocolError(
                    f"REPORT_MOTION needs a standard command byte, got 0x{ev.command:02X}"
                )
            ex.append((Kind.MOTION, REPORT_MOTION, ev.command))
        elif isinstance(ev, InsertMarker):
            ex.append((Kind.MARKER, INSERT_MARKER, ev.marker))
        elif isinstance(ev, SetBaud):
            ex.append((Kind.ECHO, SET_BAUD, 0))
        elif isinstance(ev, EndSession):
            if self.state not in _NO_SESSION:
                ex.append((Kind.ECHO, END_SESSION, 0))
        elif isinstance(ev, ConfigRequest):
            cmd = ev.command
            ex.append((_CONFIG_KIND.get(cmd, Kind.ECHO), cmd, 0))
            if cmd in PASSWORD_COMMANDS:
                self._rs.password_command = cmd
        elif isinstance(ev, PasswordSubmitted):
            ex.append((Kind.PASSWORD, ev.command, 0))
        # SignOnAttempt, Begin, UnknownCommand and PasswordArguments get no reply in a session

    def _enter(self, new: State) -> None:
        old = self.state
        if new is old:
            return
        self.state = new
        if old is State.STREAMING:
            self.stream_command = None
        if new is State.SIGNON:
            self._expect.clear()  # nothing asked in the old session will be answered
            self.stream_command = None

    # -------------------------------------------------------------- receiving
    def receive_data(self, data: bytes) -> None:
        """Buffer received bytes; never parses (call ``next_event()``)."""
        self.bytes_received += len(data)
        rs = self._rs
        buf = rs.buf
        if rs.pos:
            del buf[: rs.pos]
            rs.pos = 0
        buf += data
        excess = len(buf) - self.max_buffer
        if excess > 0:
            del buf[:excess]
            self.overflow_bytes += excess
            rs.decode_errors += 1

    def next_event(self) -> Event | _NeedData:
        """The peer's next complete event, or :data:`NEED_DATA`; never raises on bad input.

        Malformed bytes are counted in ``decode_errors`` and skipped; a reply
        that started but cannot be decoded is a ``ReplyError`` event.
        """
        if self._ready:
            return self._ready.popleft()
        ev = self._read(self._rs)
        if type(ev) is StandardPacket or isinstance(ev, _NeedData):
            return ev  # a packet never changes the state (tested against the table)
        new = transition(self.their_role, self.state, ev)
        if new is not None:
            if isinstance(ev, MotionStarted):
                self.stream_command = ev.command
            self._enter(new)
        return ev

    # ------------------------------------------------------------- lifecycle
    def start_signon(self) -> None:
        """Back to sign-on (a new attempt, a device that was power-cycled): forget everything."""
        self.clear()
        self._expect.clear()
        self.state = State.SIGNON
        self.stream_command = None

    def abandon(self) -> None:
        """Forget the replies still expected (the device did not answer in time)."""
        self._expect.clear()

    def clear(self) -> None:
        """Forget everything buffered (after the host flushed its input)."""
        rs = self._rs
        rs.buf.clear()
        rs.pos = 0
        rs.ready.clear()

    @property
    def expecting(self) -> int:
        """How many replies are still expected."""
        return len(self._expect)

    @property
    def buffered(self) -> int:
        """Bytes received and not yet handed out as events."""
        rs = self._rs
        n = len(rs.buf) - rs.pos
        if self._ready:
            n += sum(LAYOUTS[p.command & 0x3F][0] for p in self._ready)
        return n

    def peek(self) -> int | None:
        """The byte after the last event returned, or None (the driver's framing check)."""
        if self._ready:
            return self._ready[0].command  # the next packet of a run: a header
        rs = self._rs
        return rs.buf[rs.pos] if rs.pos < len(rs.buf) else None

    def peek_timer(self, header: int) -> int | None:
        """The timer of the next packet if it is here whole, with ``header`` and a timer, else None.

        The plausibility check's look-ahead: nothing is decoded or consumed,
        and a packet not yet received whole is no answer (nothing waits).
        """
        ready = self._ready
        if ready:
            nxt = ready[0]  # the next packet of a run decoded at once
            return nxt.timer if nxt.command == header else None
        rs = self._rs
        buf, pos = rs.buf, rs.pos
        if len(buf) - pos < 4 or buf[pos] != header:
            return None
        size, has_timer = LAYOUTS[header & 0x3F][:2]
        if not has_timer or len(buf) - pos < size or not buf[pos + 1 : pos + size].isascii():
            return None
        return (buf[pos + 2] << 7) | buf[pos + 3]
