"""Readers: buffered bytes to events, one reader per (peer's role, state).

A reader looks at a :class:`ReadState` (the receive buffer, the read position,
the replies expected, the counters) and returns one event, having consumed its
bytes, or :data:`NEED_DATA` (h11's ``None``). ``READERS[their_role][state]``
picks it. The host's readers parse device replies, the device's readers host
requests. A reader moves no protocol state: what it returns does, through the
table in :mod:`._state` (a runaway password is the event
:class:`~._events.PasswordRunaway`).

Framing follows the facts sheet (``shared/protocol/HCI.md`` §2–3). A standard
packet is self-describing: its header is the command byte with bit 7 set, its
length follows from the header, and only the header has bit 7 set. A config
reply is plain 8-bit data, so it is only read when one was asked for (the
host's queue of expected replies, filled by ``Connection.send``).
Resynchronisation uses the bit-7 rule: garbage, a truncated packet or a
payload byte with bit 7 set costs at most that packet, is counted in
``decode_errors``, and parsing restarts at the next byte with bit 7 set. So
the host's readers never raise: a peer cannot drive the codec into an error.
"""

from __future__ import annotations

import enum
import re
import struct
from collections import deque
from collections.abc import Callable
from typing import Final

from ._commands import (
    BEGIN,
    CONFIG_ARGUMENTS,
    CONFIG_BIT,
    END_SESSION,
    INSERT_MARKER,
    LAST_CONFIG,
    LAYOUTS,
    MAX_BLOCK,
    MAX_STRING,
    PACKET_MARKER,
    PASSWORD_ARGUMENTS,
    PASSWORD_COMMANDS,
    REPORT_MOTION,
    SET_BAUD,
    SIGNON,
)
from ._events import (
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
    PasswordRunaway,
    PasswordSubmitted,
    ProductId,
    ReplyError,
    ReportMotion,
    SetBaud,
    SignOnAttempt,
    SignOnEcho,
    StandardPacket,
    StandardRequest,
    StringReply,
    UnknownCommand,
    parsed,
)
from ._state import DEVICE, HOST, Role, State


class _NeedData:
    __slots__ = ()

    def __repr__(self) -> str:
        return "NEED_DATA"


#: Returned by ``next_event()`` when the buffer holds no complete event.
NEED_DATA: Final = _NeedData()

_HIGH = re.compile(rb"[\x80-\xff]")
_MAXES = struct.Struct(">BH8BB6H")
_MOTION = struct.Struct(">HBB8B6H")
_HOME_REF = struct.Struct(">6h")


class Kind(enum.Enum):
    """The kind of reply a request asks for (the host's queue of expectations)."""

    PACKET = 0
    STRING = 1
    MAXES = 2
    PARAMS = 3
    EXT = 4
    HOMEREF = 5
    MARKER = 6
    ECHO = 7
    MOTION = 8
    PASSWORD = 9


class ReadState:
    """What the readers read and move, apart from the protocol state (``Connection`` owns that).

    ``buf[pos:]`` is what is not yet handed out; ``expect`` the host's queue of
    expected replies, ``(kind, echo byte, extra)``, filled by ``Connection.send``;
    ``ready`` the rest of a run of packets decoded at once; ``decode_errors``
    the bytes or packets skipped; ``password_command`` the password command in
    flight.
    """

    __slots__ = ("buf", "decode_errors", "expect", "password_command", "pos", "ready")

    def __init__(self) -> None:
        self.buf = bytearray()
        self.pos = 0
        self.expect: deque[tuple[Kind, int, int]] = deque()
        self.ready: deque[StandardPacket] = deque()
        self.decode_errors = 0
        self.password_command = 0

    def skip_to(self, token: bytes) -> bool:
        """Consume through ``token`` if buffered; else keep only a possible prefix of it."""
        buf, pos = self.buf, self.pos
        i = buf.find(token, pos)
        if i < 0:
            self.pos = max(pos, len(buf) - len(token) + 1)
            return False
        self.pos = i + len(token)
        return True


def decode_maxes(body: bytes) -> Maxes:
    """The 24 bytes after GET_MAXES' echo."""
    v = _MAXES.unpack(body)
    return parsed(Maxes, v[0], v[1], tuple(v[2:10]), v[10], tuple(v[11:17]))


def decode_report_motion(args: bytes) -> ReportMotion:
    """The 24 argument bytes after REPORT_MOTION (the command as received, bit 7 set)."""
    v = _MOTION.unpack(args)
    return parsed(ReportMotion, v[0], v[1] | PACKET_MARKER, v[2], tuple(v[3:11]), tuple(v[11:17]))


# ------------------------------------------------------------- host's readers
def _signon_echo(rs: ReadState) -> Event | _NeedData:
    return SignOnEcho() if rs.skip_to(SIGNON) else NEED_DATA


def _locked(rs: ReadState) -> Event | _NeedData:
    rs.pos = len(rs.buf)  # extra echoes; the host flushes here anyway
    return NEED_DATA


def _product_id(rs: ReadState) -> Event | _NeedData:
    buf, pos, n = rs.buf, rs.pos, len(rs.buf)
    while buf.startswith(SIGNON, pos):  # a late extra echo
        pos += len(SIGNON)
    rs.pos = pos
    i = buf.find(0, pos, pos + MAX_STRING + 1)
    if i < 0:
        if n - pos > MAX_STRING:
            rs.pos = n
            rs.decode_errors += 1
            return ReplyError(None, "product id longer than 64 bytes", bytes(buf[pos:n]))
        return NEED_DATA
    rs.pos = i + 1
    return parsed(ProductId, buf[pos:i].decode("latin-1"))


def _reply(rs: ReadState) -> Event | _NeedData:
    """Session replies: standard packets by the bit-7 rule, config replies when expected."""
    buf = rs.buf
    n = len(buf)
    ex = rs.expect
    while True:
        pos = rs.pos
        if pos >= n:
            return NEED_DATA
        b = buf[pos]
        if ex and ex[0][0] is Kind.PASSWORD:  # one plain byte: 0xFF = accepted
            rs.pos = pos + 1
            return parsed(PasswordReply, ex.popleft()[1], b == 0xFF)
        if b < PACKET_MARKER:  # garbage: skip to the next possible header
            m = _HIGH.search(buf, pos)
            rs.pos = m.start() if m else n
            rs.decode_errors += 1
            continue
        if not b & CONFIG_BIT:
            size, has_timer, n_an, a_bytes, n_enc = LAYOUTS[b & 0x3F]
            end = pos + size
            if end > n:
                # incomplete; but a header among the bytes so far cuts it short now
                m = _HIGH.search(buf, pos + 1)
                if m is None:
                    return NEED_DATA
                rs.pos = m.start()
                rs.decode_errors += 1
                continue
            payload = buf[pos + 1 : end]
            if not payload.isascii():  # truncated packet: restart at the high byte
                rs.pos = pos + 1 + _HIGH.search(payload).start()  # type: ignore[union-attr]
                rs.decode_errors += 1
                continue
            rs.pos = end
            if ex:
                if ex[0][1] == b and ex[0][0] is Kind.PACKET:
                    ex.popleft()
            elif end + size <= n and buf[end] == b:
                return _packet_run(rs, buf, pos, b, has_timer, n_an, a_bytes, n_enc, size)
            return _packet(buf, pos, b, has_timer, n_an, a_bytes, n_enc)
        # a config byte: only meaningful as the echo we are waiting for
        if not ex or ex[0][1] != b or ex[0][0] is Kind.PACKET:
            rs.pos = pos + 1
            rs.decode_errors += 1
            continue
        ev = _config_reply(rs, ex[0], pos, n)
        if ev is not NEED_DATA:
            ex.popleft()
        return ev


#: ``unpack_from`` of every standard packet's bytes, by header (``command & 0x3F``).
_UNPACK: Final = tuple(struct.Struct(f"{layout[0]}B").unpack_from for layout in LAYOUTS)
_tuple_new = tuple.__new__


def _packet(
    buf: bytearray, pos: int, b: int, has_timer: bool, n_an: int, a_bytes: int, n_enc: int
) -> StandardPacket:
    t = _UNPACK[b & 0x3F](buf, pos)  # every byte of the packet in one call
    p = 2
    timer = None
    if has_timer:
        timer = (t[2] << 7) | t[3]
        p = 4
    analogs: tuple[int, ...] = ()
    if n_an:
        extra = t[p + a_bytes - 1]
        analogs = tuple(
            (t[p + i] << 1) | ((extra >> (6 - i)) & 1 if i < 7 else 0) for i in range(n_an)
        )
        p += a_bytes
    if n_enc == 6:
        encoders: tuple[int, ...] = (
            (t[p] << 7) | t[p + 1],
            (t[p + 2] << 7) | t[p + 3],
            (t[p + 4] << 7) | t[p + 5],
            (t[p + 6] << 7) | t[p + 7],
            (t[p + 8] << 7) | t[p + 9],
            (t[p + 10] << 7) | t[p + 11],
        )
    else:
        encoders = tuple((t[p + 2 * i] << 7) | t[p + 2 * i + 1] for i in range(n_enc))
    return _tuple_new(StandardPacket, (b, t[1], timer, analogs, encoders))


def _packet_run(
    rs: ReadState,
    buf: bytearray,
    pos: int,
    b: int,
    has_timer: bool,
    n_an: int,
    a_bytes: int,
    n_enc: int,
    size: int,
) -> StandardPacket:
    """A stream's packets back to back: decode them all at once, hand them out one by one.

    Nothing is expected, so no config reply can be among them; each further
    packet must start with the same header, be complete and carry no high
    byte, else the run stops and the general reader takes over there.
    """
    first = _packet(buf, pos, b, has_timer, n_an, a_bytes, n_enc)
    ready = rs.ready
    n = len(buf)
    end = pos + size
    while end + size <= n and buf[end] == b and buf[end + 1 : end + size].isascii():
        ready.append(_packet(buf, end, b, has_timer, n_an, a_bytes, n_enc))
        end += size
    rs.pos = end
    return first


def _config_reply(
    rs: ReadState, expected: tuple[Kind, int, int], pos: int, n: int
) -> Event | _NeedData:
    kind, cmd, extra = expected
    if kind is Kind.STRING:
        return _string_reply(rs, cmd, pos, n)
    if kind is Kind.PARAMS or kind is Kind.EXT:
        return _block_reply(rs, kind, cmd, pos, n)
    buf = rs.buf
    if kind is Kind.MAXES:
        end = pos + 25
        if end > n:
            return NEED_DATA
        rs.pos = end
        return decode_maxes(bytes(buf[pos + 1 : end]))
    if kind is Kind.HOMEREF:
        end = pos + 13
        if end > n:
            return NEED_DATA
        rs.pos = end
        return parsed(HomeRef, _HOME_REF.unpack(buf[pos + 1 : end]))
    if kind is Kind.MARKER:
        if n - pos < 2:
            return NEED_DATA
        rs.pos = pos + 2
        if buf[pos + 1] != extra:
            rs.decode_errors += 1
            return ReplyError(
                cmd, f"marker {buf[pos + 1]} echoed, {extra} sent", bytes(buf[pos : pos + 2])
            )
        return parsed(MarkerEcho, extra)
    rs.pos = pos + 1
    if kind is Kind.MOTION:
        return parsed(MotionStarted, extra)
    return parsed(Echo, cmd)


def _string_reply(rs: ReadState, cmd: int, pos: int, n: int) -> Event | _NeedData:
    """A NUL-terminated identity string (at most :data:`MAX_STRING` bytes) after its echo."""
    buf = rs.buf
    i = buf.find(0, pos + 1, pos + 2 + MAX_STRING)
    if i < 0:
        if n - pos - 1 > MAX_STRING:
            rs.pos = pos + 1
            rs.decode_errors += 1
            return ReplyError(cmd, "string reply longer than 64 bytes", bytes(buf[pos:n]))
        return NEED_DATA
    rs.pos = i + 1
    return parsed(StringReply, cmd, buf[pos + 1 : i].decode("latin-1"))


def _block_reply(rs: ReadState, kind: Kind, cmd: int, pos: int, n: int) -> Event | _NeedData:
    """A GET_PARAMS or GET_EXT_PARAMS block: its echo, a length byte and that many bytes."""
    buf = rs.buf
    if n - pos < 2:
        return NEED_DATA
    length = buf[pos + 1]
    if length > MAX_BLOCK:
        rs.pos = pos + 2
        rs.decode_errors += 1
        return ReplyError(cmd, f"block length {length} > {MAX_BLOCK}", bytes(buf[pos : pos + 2]))
    end = pos + 2 + length
    if end > n:
        return NEED_DATA
    rs.pos = end
    data = bytes(buf[pos + 2 : end])
    return parsed(ParamBlock, data) if kind is Kind.PARAMS else parsed(ExtParams, data)


# ----------------------------------------------------------- device's readers
def _signon_attempt(rs: ReadState) -> Event | _NeedData:
    return SignOnAttempt() if rs.skip_to(SIGNON) else NEED_DATA


def _begin(rs: ReadState) -> Event | _NeedData:
    buf, pos, n = rs.buf, rs.pos, len(rs.buf)
    i = buf.find(BEGIN, pos)
    j = buf.find(END_SESSION, pos, i if i >= 0 else n)
    if j >= 0:
        rs.pos = j + 1
        return EndSession()
    if i < 0:
        rs.pos = max(pos, n - len(BEGIN) + 1)
        return NEED_DATA
    rs.pos = i + len(BEGIN)
    return Begin()


def _nothing(rs: ReadState) -> Event | _NeedData:
    """The peer must wait for us (our verdict, our product id): its bytes stay buffered."""
    return NEED_DATA


def _password(rs: ReadState) -> Event | _NeedData:
    buf, pos, n = rs.buf, rs.pos, len(rs.buf)
    i = buf.find(0, pos)
    if i < 0:
        if n - pos > MAX_STRING:  # runaway: drop it, count it; the event ends the flow
            rs.pos = n
            rs.decode_errors += 1
            return PasswordRunaway()
        return NEED_DATA
    rs.pos = i + 1
    return parsed(PasswordSubmitted, rs.password_command, bytes(buf[pos:i]))


def _arguments(rs: ReadState) -> Event | _NeedData:
    buf, pos, n = rs.buf, rs.pos, len(rs.buf)
    command = rs.password_command
    need = PASSWORD_ARGUMENTS[command]
    if n - pos < need:
        return NEED_DATA
    rs.pos = pos + need
    return parsed(PasswordArguments, command, bytes(buf[pos : pos + need]))


def _request(rs: ReadState) -> Event | _NeedData:
    buf, pos, n = rs.buf, rs.pos, len(rs.buf)
    if pos >= n:
        return NEED_DATA
    cmd = buf[pos] | PACKET_MARKER
    if not cmd & CONFIG_BIT:
        rs.pos = pos + 1
        return parsed(StandardRequest, cmd)
    nargs = CONFIG_ARGUMENTS.get(cmd, 0)
    if n - pos - 1 < nargs:
        return NEED_DATA
    rs.pos = pos + 1 + nargs
    if cmd == SET_BAUD:
        return parsed(SetBaud, buf[pos + 1])
    if cmd == REPORT_MOTION:
        return decode_report_motion(bytes(buf[pos + 1 : pos + 25]))
    if cmd == INSERT_MARKER:
        return parsed(InsertMarker, buf[pos + 1])
    if cmd == END_SESSION:
        return EndSession()
    if cmd > LAST_CONFIG:
        return parsed(UnknownCommand, cmd)
    if cmd in PASSWORD_COMMANDS:
        rs.password_command = cmd
    return parsed(ConfigRequest, cmd)


Reader = Callable[[ReadState], Event | _NeedData]

#: ``READERS[their_role][state]``: who sent the bytes, and the state we are in.
READERS: Final[dict[Role, dict[State, Reader]]] = {
    DEVICE: {  # what the host reads
        State.SIGNON: _signon_echo,
        State.LOCKED: _locked,
        State.AWAIT_ID: _product_id,
        State.SESSION: _reply,
        State.STREAMING: _reply,
        State.ENDING: _reply,
        State.PASSWORD: _reply,
        State.VERDICT: _reply,
        State.ARGUMENTS: _reply,
    },
    HOST: {  # what the device reads
        State.SIGNON: _signon_attempt,
        State.LOCKED: _begin,
        State.AWAIT_ID: _nothing,
        State.SESSION: _request,
        State.STREAMING: _request,
        State.ENDING: _nothing,
        State.PASSWORD: _password,
        State.VERDICT: _nothing,
        State.ARGUMENTS: _arguments,
    },
}
