"""Readers: buffered bytes to events, one reader per (peer's role, state).

A reader looks at the connection's receive buffer from its read position and
returns one event, having consumed its bytes, or :data:`NEED_DATA` (h11's
``None``). ``READERS[their_role][state]`` picks it. The host's readers parse
device replies, the device's readers host requests.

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
from collections.abc import Callable
from typing import TYPE_CHECKING, Final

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

if TYPE_CHECKING:
    from ._connection import Connection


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


def decode_maxes(body: bytes) -> Maxes:
    """The 24 bytes after GET_MAXES' echo."""
    v = _MAXES.unpack(body)
    return parsed(Maxes, v[0], v[1], tuple(v[2:10]), v[10], tuple(v[11:17]))


def decode_report_motion(args: bytes) -> ReportMotion:
    """The 24 argument bytes after REPORT_MOTION (the command as received, bit 7 set)."""
    v = _MOTION.unpack(args)
    return parsed(ReportMotion, v[0], v[1] | PACKET_MARKER, v[2], tuple(v[3:11]), tuple(v[11:17]))


# ------------------------------------------------------------- host's readers
def _signon_echo(conn: Connection) -> Event | _NeedData:
    return SignOnEcho() if conn._skip_to(SIGNON) else NEED_DATA


def _locked(conn: Connection) -> Event | _NeedData:
    conn._pos = len(conn._buf)  # extra echoes; the host flushes here anyway
    return NEED_DATA


def _product_id(conn: Connection) -> Event | _NeedData:
    buf, pos, n = conn._buf, conn._pos, len(conn._buf)
    while buf.startswith(SIGNON, pos):  # a late extra echo
        pos += len(SIGNON)
    conn._pos = pos
    i = buf.find(0, pos, pos + MAX_STRING + 1)
    if i < 0:
        if n - pos > MAX_STRING:
            conn._pos = n
            conn.decode_errors += 1
            return ReplyError(None, "product id longer than 64 bytes", bytes(buf[pos:n]))
        return NEED_DATA
    conn._pos = i + 1
    return parsed(ProductId, buf[pos:i].decode("latin-1"))


def _reply(conn: Connection) -> Event | _NeedData:
    """Session replies: standard packets by the bit-7 rule, config replies when expected."""
    buf = conn._buf
    n = len(buf)
    ex = conn._expect
    while True:
        pos = conn._pos
        if pos >= n:
            return NEED_DATA
        b = buf[pos]
        if ex and ex[0][0] is Kind.PASSWORD:  # one plain byte: 0xFF = accepted
            conn._pos = pos + 1
            return parsed(PasswordReply, ex.popleft()[1], b == 0xFF)
        if b < PACKET_MARKER:  # garbage: skip to the next possible header
            m = _HIGH.search(buf, pos)
            conn._pos = m.start() if m else n
            conn.decode_errors += 1
            continue
        if not b & CONFIG_BIT:
            size, has_timer, n_an, a_bytes, n_enc = LAYOUTS[b & 0x3F]
            end = pos + size
            if end > n:
                # incomplete; but a header among the bytes so far cuts it short now
                m = _HIGH.search(buf, pos + 1)
                if m is None:
                    return NEED_DATA
                conn._pos = m.start()
                conn.decode_errors += 1
                continue
            payload = buf[pos + 1 : end]
            if not payload.isascii():  # truncated packet: restart at the high byte
                conn._pos = pos + 1 + _HIGH.search(payload).start()  # type: ignore[union-attr]
                conn.decode_errors += 1
                continue
            conn._pos = end
            if ex:
                if ex[0][1] == b and ex[0][0] is Kind.PACKET:
                    ex.popleft()
            elif end + size <= n and buf[end] == b:
                return _packet_run(conn, buf, pos, b, has_timer, n_an, a_bytes, n_enc, size)
            return _packet(buf, pos, b, has_timer, n_an, a_bytes, n_enc)
        # a config byte: only meaningful as the echo we are waiting for
        if not ex or ex[0][1] != b or ex[0][0] is Kind.PACKET:
            conn._pos = pos + 1
            conn.decode_errors += 1
            continue
        ev = _config_reply(conn, ex[0], pos, n)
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
    conn: Connection,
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
    ready = conn._ready
    n = len(buf)
    end = pos + size
    while end + size <= n and buf[end] == b and buf[end + 1 : end + size].isascii():
        ready.append(_packet(buf, end, b, has_timer, n_an, a_bytes, n_enc))
        end += size
    conn._pos = end
    return first


def _config_reply(
    conn: Connection, expected: tuple[Kind, int, int], pos: int, n: int
) -> Event | _NeedData:
    kind, cmd, extra = expected
    buf = conn._buf
    if kind is Kind.STRING:
        i = buf.find(0, pos + 1, pos + 2 + MAX_STRING)
        if i < 0:
            if n - pos - 1 > MAX_STRING:
                conn._pos = pos + 1
                conn.decode_errors += 1
                return ReplyError(cmd, "string reply longer than 64 bytes", bytes(buf[pos:n]))
            return NEED_DATA
        conn._pos = i + 1
        return parsed(StringReply, cmd, buf[pos + 1 : i].decode("latin-1"))
    if kind is Kind.PARAMS or kind is Kind.EXT:
        if n - pos < 2:
            return NEED_DATA
        length = buf[pos + 1]
        if length > MAX_BLOCK:
            conn._pos = pos + 2
            conn.decode_errors += 1
            return ReplyError(
                cmd, f"block length {length} > {MAX_BLOCK}", bytes(buf[pos : pos + 2])
            )
        end = pos + 2 + length
        if end > n:
            return NEED_DATA
        conn._pos = end
        data = bytes(buf[pos + 2 : end])
        return parsed(ParamBlock, data) if kind is Kind.PARAMS else parsed(ExtParams, data)
    if kind is Kind.MAXES:
        end = pos + 25
        if end > n:
            return NEED_DATA
        conn._pos = end
        return decode_maxes(bytes(buf[pos + 1 : end]))
    if kind is Kind.HOMEREF:
        end = pos + 13
        if end > n:
            return NEED_DATA
        conn._pos = end
        return parsed(HomeRef, _HOME_REF.unpack(buf[pos + 1 : end]))
    if kind is Kind.MARKER:
        if n - pos < 2:
            return NEED_DATA
        conn._pos = pos + 2
        if buf[pos + 1] != extra:
            conn.decode_errors += 1
            return ReplyError(
                cmd, f"marker {buf[pos + 1]} echoed, {extra} sent", bytes(buf[pos : pos + 2])
            )
        return parsed(MarkerEcho, extra)
    conn._pos = pos + 1
    if kind is Kind.MOTION:
        return parsed(MotionStarted, extra)
    return parsed(Echo, cmd)


# ----------------------------------------------------------- device's readers
def _signon_attempt(conn: Connection) -> Event | _NeedData:
    return SignOnAttempt() if conn._skip_to(SIGNON) else NEED_DATA


def _begin(conn: Connection) -> Event | _NeedData:
    buf, pos, n = conn._buf, conn._pos, len(conn._buf)
    i = buf.find(BEGIN, pos)
    j = buf.find(END_SESSION, pos, i if i >= 0 else n)
    if j >= 0:
        conn._pos = j + 1
        return EndSession()
    if i < 0:
        conn._pos = max(pos, n - len(BEGIN) + 1)
        return NEED_DATA
    conn._pos = i + len(BEGIN)
    return Begin()


def _nothing(conn: Connection) -> Event | _NeedData:
    """The peer must wait for us (our verdict, our product id): its bytes stay buffered."""
    return NEED_DATA


def _password(conn: Connection) -> Event | _NeedData:
    buf, pos, n = conn._buf, conn._pos, len(conn._buf)
    i = buf.find(0, pos)
    if i < 0:
        if n - pos > MAX_STRING:  # runaway: give up the password flow
            conn._give_up(State.SESSION)
        return NEED_DATA
    conn._pos = i + 1
    return parsed(PasswordSubmitted, conn._password_command, bytes(buf[pos:i]))


def _arguments(conn: Connection) -> Event | _NeedData:
    buf, pos, n = conn._buf, conn._pos, len(conn._buf)
    command = conn._password_command
    need = PASSWORD_ARGUMENTS[command]
    if n - pos < need:
        return NEED_DATA
    conn._pos = pos + need
    return parsed(PasswordArguments, command, bytes(buf[pos : pos + need]))


def _request(conn: Connection) -> Event | _NeedData:
    buf, pos, n = conn._buf, conn._pos, len(conn._buf)
    if pos >= n:
        return NEED_DATA
    cmd = buf[pos] | PACKET_MARKER
    if not cmd & CONFIG_BIT:
        conn._pos = pos + 1
        return parsed(StandardRequest, cmd)
    nargs = CONFIG_ARGUMENTS.get(cmd, 0)
    if n - pos - 1 < nargs:
        return NEED_DATA
    conn._pos = pos + 1 + nargs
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
        conn._password_command = cmd
    return parsed(ConfigRequest, cmd)


Reader = Callable[["Connection"], "Event | _NeedData"]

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
