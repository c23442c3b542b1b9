"""The Immersion HCI protocol as a sans-I/O codec (after h11).

Nothing here touches a port or a clock. Request builders return bytes; the two
connections turn received bytes into events:

* :class:`HostConnection` is the driver's end. ``send(data)`` records what was
  asked (it runs a shadow :class:`DeviceConnection` over the outgoing bytes,
  so host and device parse requests with the same code), ``receive_data(data)``
  buffers, ``next_event()`` returns an event or :data:`NEED_DATA`.
* :class:`DeviceConnection` is the emulator's end: it parses requests, and the
  ``build_*`` functions make the replies.

Framing follows the facts sheet (``shared/protocol/HCI.md`` §2–3). A standard
packet is self-describing: its header is the command byte with bit 7 set, its
length follows from the header, and only the header has bit 7 set. A config
reply is plain 8-bit data, so it is only read when one was asked for (the
host's queue of expected replies). Resynchronisation uses the bit-7 rule:
garbage, a truncated packet or a payload byte with bit 7 set costs at most that
packet, is counted in ``decode_errors``, and parsing restarts at the next byte
with bit 7 set. The receive buffer is capped; overflow drops the oldest bytes
(counted) instead of growing without bound.
"""

from __future__ import annotations

import enum
import re
import struct
from collections import deque
from collections.abc import Sequence
from typing import Final

from .events import (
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
)


class _NeedData:
    __slots__ = ()

    def __repr__(self) -> str:
        return "NEED_DATA"


#: Returned by ``next_event()`` when the buffer holds no complete event.
NEED_DATA: Final = _NeedData()

# ------------------------------------------------------------------ command byte
PACKET_MARKER = 0x80
CONFIG_BIT = 0x40
TIMER_BIT = 0x20
FUTURE_BIT = 0x10
ANALOG_BITS = 0x0C
ENCODER_BITS = 0x03

GET_PARAMS = 0xC0
GET_HOME_REF = 0xC1
HOME_POS = 0xC2
SET_HOME = 0xC3
SET_BAUD = 0xC4
END_SESSION = 0xC5
GET_MAXES = 0xC6
SET_PARAMS = 0xC7
GET_PROD_NAME = 0xC8
GET_PROD_ID = 0xC9
GET_MODEL_NAME = 0xCA
GET_SERNUM = 0xCB
GET_COMMENT = 0xCC
GET_PRM_FORMAT = 0xCD
GET_VERSION = 0xCE
REPORT_MOTION = 0xCF
SET_HOME_REF = 0xD0
RESTORE_FACTORY = 0xD1
INSERT_MARKER = 0xD2
GET_EXT_PARAMS = 0xD3
LAST_CONFIG = GET_EXT_PARAMS

STRING_COMMANDS: Final = frozenset(range(GET_PROD_NAME, GET_VERSION + 1))
PASSWORD_COMMANDS: Final = frozenset((SET_HOME, SET_PARAMS, SET_HOME_REF, RESTORE_FACTORY))
#: Argument bytes after an accepted password. Not documented: SET_HOME and
#: SET_HOME_REF follow the SDK (it sends 2 × 7 bytes), SET_PARAMS a DH0.5 block.
PASSWORD_ARGUMENTS: Final = {SET_HOME: 14, SET_HOME_REF: 14, SET_PARAMS: 36, RESTORE_FACTORY: 0}
ECHO_ONLY: Final = frozenset((HOME_POS, SET_BAUD, END_SESSION))

SIGNON: Final = b"IMMC"
BEGIN: Final = b"BEGIN"
#: The sign-on attempt the SDK repeats: END_SESSION first, in case a session is open.
SIGNON_ATTEMPT: Final = bytes([END_SESSION]) + SIGNON
MAX_STRING = 64  # the SDK buffers 32; allow slack, refuse runaway strings
MAX_BLOCK = 64
DEFAULT_MAX_BUFFER = 16384

#: SET_BAUD codes (68HC11 BAUD register, 7.3728 MHz crystal) -> baud.
BAUD_CODES: Final = {
    (pre << 4) | div: rate
    for pre, rates in enumerate(
        (
            (115200, 57600, 28800, 14400, 7200, 3600, 1800, 900),
            (38400, 19200, 9600, 4800, 2400, 1200, 600, 300),
            (28800, 14400, 7200, 3600, 1800, 900, 450, 225),
            (8862, 4431, 2215, 1108, 554, 277, 138, 69),
        )
    )
    for div, rate in enumerate(rates)
}
#: The rates the device autobauds to, and the SET_BAUD code the SDK uses for each.
AUTOBAUD_RATES: Final = (9600, 14400, 19200, 28800, 38400, 57600, 115200)
BAUD_CODE_FOR: Final = {
    115200: 0x00,
    57600: 0x01,
    28800: 0x02,
    14400: 0x03,
    38400: 0x10,
    19200: 0x11,
    9600: 0x12,
}

_ANALOG_COUNT = (0, 2, 4, 8)
_ANALOG_BYTES = (0, 3, 5, 9)
_ENCODER_COUNT = (0, 5, 7, 6)  # encoder bits 00, 01, 10, 11


def _layout(command: int) -> tuple[int, bool, int, int, int]:
    """(size, timer, n_analogs, analog_bytes, n_encoders) of a standard packet."""
    timer = bool(command & TIMER_BIT)
    a = (command & ANALOG_BITS) >> 2
    n_enc = _ENCODER_COUNT[command & ENCODER_BITS]
    size = 2 + 2 * timer + _ANALOG_BYTES[a] + 2 * n_enc
    return size, timer, _ANALOG_COUNT[a], _ANALOG_BYTES[a], n_enc


#: Layout of each standard header, indexed by ``command & 0x3F``.
LAYOUTS: Final = tuple(_layout(c) for c in range(64))


def packet_size(command: int) -> int:
    """Bytes in the reply to standard command ``command`` (bit 7 ignored)."""
    if command & CONFIG_BIT:
        raise ValueError(f"0x{command:02X} is a config command, not a standard one")
    return LAYOUTS[command & 0x3F][0]


def command_byte(*, timer: bool = False, analogs: int = 0, encoders: int = 6) -> int:
    """A standard command byte by the SDK's rule (bit 7 clear, as hosts send it)."""
    if not 0 <= analogs <= 8 or not 0 <= encoders <= 7:
        raise ValueError(f"analogs must be 0…8 and encoders 0…7, got {analogs}, {encoders}")
    cmd = TIMER_BIT if timer else 0
    if analogs > 4:
        cmd |= 0x0C
    elif analogs > 2:
        cmd |= 0x08
    elif analogs >= 1:
        cmd |= 0x04
    if encoders > 6:
        cmd |= 0x02
    elif encoders == 6:
        cmd |= 0x03
    elif encoders >= 1:
        cmd |= 0x01
    return cmd


# -------------------------------------------------------------- request builders
def signon_request() -> bytes:
    """One sign-on attempt: END_SESSION, then ``IMMC``."""
    return SIGNON_ATTEMPT


def begin_request() -> bytes:
    return BEGIN


def command_request(command: int) -> bytes:
    """A one-byte request: a standard command or an argument-less config command."""
    if not 0 <= command <= 0xFF:
        raise ValueError(f"a command is one byte, got {command}")
    return bytes((command,))


def report_motion_request(
    *,
    delay: int = 0,
    command: int = 0x03,
    button_mask: int = 0,
    analog_thresholds: Sequence[int] = (0,) * 8,
    encoder_thresholds: Sequence[int] = (0,) * 6,
) -> bytes:
    """REPORT_MOTION and its 24 argument bytes (all thresholds 0 = fixed rate)."""
    rm = ReportMotion(
        delay, command, button_mask, tuple(analog_thresholds), tuple(encoder_thresholds)
    )
    if not 0 <= delay <= 0xFFFF:
        raise ValueError(f"REPORT_MOTION delay must be 0…65535 ticks, got {delay}")
    if command & CONFIG_BIT:
        raise ValueError(f"REPORT_MOTION needs a standard command byte, got 0x{command:02X}")
    if len(rm.analog_thresholds) != 8 or len(rm.encoder_thresholds) != 6:
        raise ValueError("REPORT_MOTION takes 8 controller and 6 encoder thresholds")
    if not 0 <= button_mask <= 0x7F or not all(0 <= t <= 0xFF for t in rm.analog_thresholds):
        raise ValueError("button mask and controller thresholds must be 0…127 / 0…255")
    if not all(0 <= t <= 0xFFFF for t in rm.encoder_thresholds):
        raise ValueError("encoder thresholds must be 0…65535 counts")
    return struct.pack(
        ">BHBB8B6H",
        REPORT_MOTION,
        delay,
        command & 0x7F,
        button_mask,
        *rm.analog_thresholds,
        *rm.encoder_thresholds,
    )


def insert_marker_request(marker: int) -> bytes:
    if not 0 <= marker <= 0xFF:
        raise ValueError(f"a marker is one byte, got {marker}")
    return bytes((INSERT_MARKER, marker))


def set_baud_request(baud: int) -> bytes:
    """SET_BAUD for one of the rates the SDK knows (see :data:`BAUD_CODE_FOR`)."""
    try:
        code = BAUD_CODE_FOR[baud]
    except KeyError:
        raise ValueError(f"baud must be one of {sorted(BAUD_CODE_FOR)}, got {baud}") from None
    return bytes((SET_BAUD, code))


def password_request(serial: str) -> bytes:
    """The password of a password command: the serial number and a NUL."""
    return serial.encode("latin-1") + b"\0"


# ---------------------------------------------------------------- reply builders
def build_packet(
    command: int,
    buttons: int,
    encoders: Sequence[int],
    *,
    timer: int = 0,
    analogs: Sequence[int] = (),
) -> bytes:
    """A standard packet answering ``command``; fields the command does not ask for are left out.

    ``encoders`` and ``analogs`` are given for as many fields as the command asks
    (missing ones are sent as 0); counts are masked to 14 bits, as the device's
    registers wrap.
    """
    size, has_timer, n_an, _, n_enc = LAYOUTS[command & 0x3F]
    out = bytearray((command | PACKET_MARKER, buttons & 0x7F))
    if has_timer:
        t = timer & 0x3FFF
        out += bytes((t >> 7, t & 0x7F))
    if n_an:
        extra = 0
        for i in range(n_an):
            v = analogs[i] if i < len(analogs) else 0
            out.append((v >> 1) & 0x7F)
            if i < 7:
                extra |= (v & 1) << (6 - i)
        out.append(extra)
    for i in range(n_enc):
        c = (encoders[i] if i < len(encoders) else 0) & 0x3FFF
        out += bytes((c >> 7, c & 0x7F))
    assert len(out) == size
    return bytes(out)


def build_echo(command: int) -> bytes:
    return bytes((command | PACKET_MARKER,))


def build_product_id(text: str) -> bytes:
    """The reply to BEGIN: the product id and a NUL, with no echo byte."""
    return text.encode("latin-1") + b"\0"


def build_string_reply(command: int, text: str) -> bytes:
    return bytes((command | PACKET_MARKER,)) + text.encode("latin-1") + b"\0"


def build_maxes(
    *,
    buttons_mask: int,
    timer_max: int,
    encoder_max: Sequence[int],
    analog_max: Sequence[int] = (0,) * 8,
    extra_bits: int = 0,
) -> bytes:
    """GET_MAXES: echo and 24 bytes (encoder maxima = counts per revolution − 1)."""
    enc = [*encoder_max, *([0] * (6 - len(encoder_max)))][:6]
    an = [*analog_max, *([0] * (8 - len(analog_max)))][:8]
    return struct.pack(">BBH8BB6H", GET_MAXES, buttons_mask, timer_max, *an, extra_bits, *enc)


def build_params(block: bytes) -> bytes:
    """GET_PARAMS: echo, length byte, block."""
    return bytes((GET_PARAMS, len(block))) + block


def build_ext_params(block: bytes) -> bytes:
    """GET_EXT_PARAMS: echo, length byte, block (BETA's 2 bytes)."""
    return bytes((GET_EXT_PARAMS, len(block))) + block


def build_home_ref(values: Sequence[int]) -> bytes:
    return bytes((GET_HOME_REF,)) + struct.pack(">6h", *values)


def build_marker_echo(marker: int) -> bytes:
    return bytes((INSERT_MARKER, marker))


def decode_maxes(body: bytes) -> Maxes:
    """The 24 bytes after GET_MAXES' echo."""
    v = struct.unpack(">BH8BB6H", body)
    return Maxes(v[0], v[1], tuple(v[2:10]), v[10], tuple(v[11:17]))


def decode_report_motion(args: bytes) -> ReportMotion:
    """The 24 argument bytes after REPORT_MOTION."""
    v = struct.unpack(">HBB8B6H", args)
    return ReportMotion(v[0], v[1] | PACKET_MARKER, v[2], tuple(v[3:11]), tuple(v[11:17]))


_HIGH = re.compile(rb"[\x80-\xff]")


# --------------------------------------------------------------- device connection
class DeviceState(enum.Enum):
    SIGNON = "signon"  # waiting for IMMC (baud detect)
    LOCKED = "locked"  # IMMC echoed, waiting for BEGIN
    SESSION = "session"
    PASSWORD = "password"  # reading a password (serial + NUL)
    ARGUMENTS = "arguments"  # reading the arguments of an accepted password command


#: Fixed-size arguments of plain config commands.
_CONFIG_ARGS: Final = {SET_BAUD: 1, REPORT_MOTION: 24, INSERT_MARKER: 1}


class _Buffer:
    """A capped byte buffer with a read position (compacted lazily)."""

    def __init__(self, max_buffer: int) -> None:
        self._buf = bytearray()
        self._pos = 0
        self.max_buffer = max_buffer
        self.decode_errors = 0
        self.bytes_received = 0
        self.overflow_bytes = 0

    def receive_data(self, data: bytes) -> None:
        """Buffer received bytes; never parses (call ``next_event()``)."""
        self.bytes_received += len(data)
        if self._pos:
            del self._buf[: self._pos]
            self._pos = 0
        self._buf += data
        excess = len(self._buf) - self.max_buffer
        if excess > 0:
            del self._buf[:excess]
            self.overflow_bytes += excess
            self.decode_errors += 1

    def _skip_to(self, token: bytes) -> bool:
        """Consume through ``token`` if buffered; else keep only a possible prefix of it."""
        buf, pos = self._buf, self._pos
        i = buf.find(token, pos)
        if i < 0:
            self._pos = max(pos, len(buf) - len(token) + 1)
            return False
        self._pos = i + len(token)
        return True

    def clear(self) -> None:
        """Forget everything buffered (after the host flushed its input)."""
        self._buf.clear()
        self._pos = 0

    @property
    def buffered(self) -> int:
        return len(self._buf) - self._pos

    def peek(self) -> int | None:
        """The next unparsed byte, or None (the driver's framing check looks past a packet)."""
        return self._buf[self._pos] if self._pos < len(self._buf) else None


class DeviceConnection(_Buffer):
    """The device's end: host bytes in, request events out.

    The device answers a sign-on attempt only when it has locked onto the baud
    rate, so ``SignOnAttempt`` leaves the state alone until the device calls
    :meth:`accept_signon`; likewise a password is judged by the device
    (:meth:`password_reply`).
    """

    def __init__(self, max_buffer: int = DEFAULT_MAX_BUFFER) -> None:
        super().__init__(max_buffer)
        self.state = DeviceState.SIGNON
        self._command = 0

    def accept_signon(self) -> bytes:
        """Lock onto the line: the ``IMMC`` echo; ``BEGIN`` is awaited next."""
        self.state = DeviceState.LOCKED
        return SIGNON

    def password_reply(self, accepted: bool) -> bytes:
        """The byte answering a password; when accepted the arguments are read next."""
        if accepted and PASSWORD_ARGUMENTS.get(self._command, 0):
            self.state = DeviceState.ARGUMENTS
        else:
            self.state = DeviceState.SESSION
        return b"\xff" if accepted else b"\x00"

    def reset(self) -> None:
        """Power-up state: sign-on, nothing buffered."""
        self.clear()
        self.state = DeviceState.SIGNON

    def next_event(self) -> Event | _NeedData:
        buf, pos, n = self._buf, self._pos, len(self._buf)
        state = self.state
        if state is DeviceState.SIGNON:
            return SignOnAttempt() if self._skip_to(SIGNON) else NEED_DATA
        if state is DeviceState.LOCKED:
            i = buf.find(BEGIN, pos)
            j = buf.find(END_SESSION, pos, i if i >= 0 else n)
            if j >= 0:
                self._pos = j + 1
                self.state = DeviceState.SIGNON
                return EndSession()
            if i < 0:
                self._pos = max(pos, n - len(BEGIN) + 1)
                return NEED_DATA
            self._pos = i + len(BEGIN)
            self.state = DeviceState.SESSION
            return Begin()
        if state is DeviceState.PASSWORD:
            i = buf.find(0, pos)
            if i < 0:
                if n - pos > MAX_STRING:  # runaway: give up the password flow
                    self.decode_errors += 1
                    self._pos = n
                    self.state = DeviceState.SESSION
                return NEED_DATA
            self._pos = i + 1
            return PasswordSubmitted(self._command, bytes(buf[pos:i]))
        if state is DeviceState.ARGUMENTS:
            need = PASSWORD_ARGUMENTS[self._command]
            if n - pos < need:
                return NEED_DATA
            self._pos = pos + need
            self.state = DeviceState.SESSION
            return PasswordArguments(self._command, bytes(buf[pos : pos + need]))
        # session
        if pos >= n:
            return NEED_DATA
        cmd = buf[pos] | PACKET_MARKER
        if not cmd & CONFIG_BIT:
            self._pos = pos + 1
            return StandardRequest(cmd)
        nargs = _CONFIG_ARGS.get(cmd, 0)
        if n - pos - 1 < nargs:
            return NEED_DATA
        self._pos = pos + 1 + nargs
        if cmd == SET_BAUD:
            return SetBaud(buf[pos + 1])
        if cmd == REPORT_MOTION:
            return decode_report_motion(bytes(buf[pos + 1 : pos + 25]))
        if cmd == INSERT_MARKER:
            return InsertMarker(buf[pos + 1])
        if cmd == END_SESSION:
            self.state = DeviceState.SIGNON
            return EndSession()
        if cmd in PASSWORD_COMMANDS:
            self._command = cmd
            self.state = DeviceState.PASSWORD
            return ConfigRequest(cmd)
        if cmd > LAST_CONFIG:
            return UnknownCommand(cmd)
        return ConfigRequest(cmd)


# ----------------------------------------------------------------- host connection
class HostState(enum.Enum):
    SIGNON = "signon"  # searching the input for the IMMC echo
    LOCKED = "locked"  # echo seen; input is dropped until BEGIN is sent
    AWAIT_ID = "await_id"  # BEGIN sent; reading the product id
    SESSION = "session"
    STREAMING = "streaming"  # REPORT_MOTION echoed; unsolicited packets arrive


class _Kind(enum.Enum):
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


#: Reply kind of each argument-less config command.
_CONFIG_KIND: Final = {
    **dict.fromkeys(STRING_COMMANDS, _Kind.STRING),
    GET_MAXES: _Kind.MAXES,
    GET_PARAMS: _Kind.PARAMS,
    GET_EXT_PARAMS: _Kind.EXT,
    GET_HOME_REF: _Kind.HOMEREF,
    **dict.fromkeys(ECHO_ONLY, _Kind.ECHO),
    **dict.fromkeys(PASSWORD_COMMANDS, _Kind.ECHO),
}

_END_ECHO: Final = "end-session-echo"

#: Host state after an event is *received*: (state, event type) -> new state;
#: pairs that are missing leave the state alone. END_SESSION's echo is keyed by
#: its command byte (``Echo`` serves several commands), see ``_END_ECHO``.
#: What *sending* does (BEGIN -> AWAIT_ID, any command ends STREAMING) is in
#: ``HostConnection._expect_reply``.
HOST_TRANSITIONS: Final = {
    (HostState.SIGNON, SignOnEcho): HostState.LOCKED,
    (HostState.AWAIT_ID, ProductId): HostState.SESSION,
    (HostState.AWAIT_ID, ReplyError): HostState.SESSION,
    (HostState.SESSION, MotionStarted): HostState.STREAMING,
    (HostState.SESSION, _END_ECHO): HostState.SIGNON,
}


class HostConnection(_Buffer):
    """The host's end: device bytes in, reply events out.

    ``send()`` must see every byte the host writes, so the connection knows
    which replies to expect (a config reply is only recognisable when asked
    for). A request the device never answers leaves its expectation queued;
    the driver calls :meth:`abandon` after a timeout.

    ``next_event()`` never raises on bad input: malformed bytes are counted
    in ``decode_errors`` and skipped.
    """

    def __init__(self, max_buffer: int = DEFAULT_MAX_BUFFER) -> None:
        super().__init__(max_buffer)
        self.state = HostState.SIGNON
        self.stream_command: int | None = None
        self._expect: deque[tuple[_Kind, int, int]] = deque()  # (kind, echo, extra)
        self._shadow = DeviceConnection()

    # ---------------------------------------------------------------- sending
    def send(self, data: bytes) -> bytes:
        """Note the requests in ``data`` (bytes the host is about to write); returns ``data``."""
        sh = self._shadow
        sh.receive_data(data)
        while True:
            ev = sh.next_event()
            if ev is NEED_DATA:
                break
            self._expect_reply(ev)
        return data

    def _expect_reply(self, ev: Event) -> None:
        if self.state is HostState.STREAMING and not isinstance(ev, SignOnAttempt | Begin):
            self.state = HostState.SESSION  # any command ends streaming
            self.stream_command = None
        ex = self._expect
        if isinstance(ev, SignOnAttempt):
            self._shadow.accept_signon()  # mirror a device that locks at once
        elif isinstance(ev, Begin):
            self.state = HostState.AWAIT_ID
        elif isinstance(ev, StandardRequest):
            ex.append((_Kind.PACKET, ev.command, 0))
        elif isinstance(ev, ReportMotion):
            ex.append((_Kind.MOTION, REPORT_MOTION, ev.command))
        elif isinstance(ev, InsertMarker):
            ex.append((_Kind.MARKER, INSERT_MARKER, ev.marker))
        elif isinstance(ev, SetBaud):
            ex.append((_Kind.ECHO, SET_BAUD, 0))
        elif isinstance(ev, EndSession):
            if self.state is not HostState.SIGNON and self.state is not HostState.LOCKED:
                ex.append((_Kind.ECHO, END_SESSION, 0))
        elif isinstance(ev, ConfigRequest):
            ex.append((_CONFIG_KIND[ev.command], ev.command, 0))
            if ev.command in PASSWORD_COMMANDS:
                ex.append((_Kind.PASSWORD, ev.command, 0))
        elif isinstance(ev, PasswordSubmitted):
            self._shadow.password_reply(True)  # assume accepted so arguments parse as such
        # PasswordArguments and UnknownCommand get no reply

    def start_signon(self) -> None:
        """Back to sign-on: forget buffered input and every expected reply."""
        self.clear()
        self._expect.clear()
        self._shadow.reset()
        self.state = HostState.SIGNON
        self.stream_command = None

    def abandon(self) -> None:
        """Forget the replies still expected (the device did not answer in time)."""
        self._expect.clear()

    @property
    def expecting(self) -> int:
        """How many replies are still expected."""
        return len(self._expect)

    # -------------------------------------------------------------- receiving
    def next_event(self) -> Event | _NeedData:
        """The next complete event, or :data:`NEED_DATA`."""
        buf = self._buf
        n = len(buf)
        while True:
            pos = self._pos
            state = self.state
            if state is HostState.SIGNON:
                return self._after(SignOnEcho()) if self._skip_to(SIGNON) else NEED_DATA
            if state is HostState.LOCKED:
                self._pos = n  # extra echoes; the host flushes here anyway
                return NEED_DATA
            if state is HostState.AWAIT_ID:
                while buf.startswith(SIGNON, pos):  # a late extra echo
                    pos += len(SIGNON)
                self._pos = pos
                i = buf.find(0, pos, pos + MAX_STRING + 1)
                if i < 0:
                    if n - pos > MAX_STRING:
                        self._pos = n
                        self.decode_errors += 1
                        return self._after(
                            ReplyError(None, "product id longer than 64 bytes", bytes(buf[pos:n]))
                        )
                    return NEED_DATA
                self._pos = i + 1
                return self._after(ProductId(buf[pos:i].decode("latin-1")))
            if pos >= n:
                return NEED_DATA
            b = buf[pos]
            ex = self._expect
            if ex and ex[0][0] is _Kind.PASSWORD:  # one plain byte: 0xFF = accepted
                self._pos = pos + 1
                return PasswordReply(ex.popleft()[1], b == 0xFF)
            if b < PACKET_MARKER:  # garbage: skip to the next possible header
                m = _HIGH.search(buf, pos)
                self._pos = m.start() if m else n
                self.decode_errors += 1
                continue
            if not b & CONFIG_BIT:
                size, has_timer, n_an, a_bytes, n_enc = LAYOUTS[b & 0x3F]
                end = pos + size
                if end > n:
                    # incomplete; but a header among the bytes so far cuts it short now
                    m = _HIGH.search(buf, pos + 1)
                    if m is None:
                        return NEED_DATA
                    self._pos = m.start()
                    self.decode_errors += 1
                    continue
                payload = buf[pos + 1 : end]
                if not payload.isascii():  # truncated packet: restart at the high byte
                    self._pos = pos + 1 + _HIGH.search(payload).start()
                    self.decode_errors += 1
                    continue
                self._pos = end
                p = pos + 2
                timer = None
                if has_timer:
                    timer = (buf[p] << 7) | buf[p + 1]
                    p += 2
                analogs: tuple[int, ...] = ()
                if n_an:
                    extra = buf[p + a_bytes - 1]
                    analogs = tuple(
                        (buf[p + i] << 1) | ((extra >> (6 - i)) & 1 if i < 7 else 0)
                        for i in range(n_an)
                    )
                    p += a_bytes
                if n_enc == 6:
                    encoders = (
                        (buf[p] << 7) | buf[p + 1],
                        (buf[p + 2] << 7) | buf[p + 3],
                        (buf[p + 4] << 7) | buf[p + 5],
                        (buf[p + 6] << 7) | buf[p + 7],
                        (buf[p + 8] << 7) | buf[p + 9],
                        (buf[p + 10] << 7) | buf[p + 11],
                    )
                else:
                    encoders = tuple(
                        (buf[p + 2 * i] << 7) | buf[p + 2 * i + 1] for i in range(n_enc)
                    )
                if ex and ex[0][1] == b and ex[0][0] is _Kind.PACKET:
                    ex.popleft()
                return StandardPacket(b, buf[pos + 1], timer, analogs, encoders)
            # a config byte: only meaningful as the echo we are waiting for
            if not ex or ex[0][1] != b or ex[0][0] is _Kind.PACKET:
                self._pos = pos + 1
                self.decode_errors += 1
                continue
            ev = self._read_config(ex[0], pos, n)
            if ev is NEED_DATA:
                return NEED_DATA
            ex.popleft()
            if isinstance(ev, MotionStarted):
                self.stream_command = ev.command
            elif isinstance(ev, Echo) and ev.command == END_SESSION:
                self.stream_command = None
                return self._after(ev, _END_ECHO)
            return self._after(ev)

    def _after(self, ev: Event, key: object = None) -> Event:
        """Apply :data:`HOST_TRANSITIONS` for a received event; returns the event."""
        new = HOST_TRANSITIONS.get((self.state, key if key is not None else type(ev)))
        if new is not None:
            self.state = new
        return ev

    def _read_config(self, expected: tuple[_Kind, int, int], pos: int, n: int) -> Event | _NeedData:
        kind, cmd, extra = expected
        buf = self._buf
        if kind is _Kind.STRING:
            i = buf.find(0, pos + 1, pos + 2 + MAX_STRING)
            if i < 0:
                if n - pos - 1 > MAX_STRING:
                    self._pos = pos + 1
                    self.decode_errors += 1
                    return ReplyError(cmd, "string reply longer than 64 bytes", bytes(buf[pos:n]))
                return NEED_DATA
            self._pos = i + 1
            return StringReply(cmd, buf[pos + 1 : i].decode("latin-1"))
        if kind is _Kind.PARAMS or kind is _Kind.EXT:
            if n - pos < 2:
                return NEED_DATA
            length = buf[pos + 1]
            if length > MAX_BLOCK:
                self._pos = pos + 2
                self.decode_errors += 1
                return ReplyError(
                    cmd, f"block length {length} > {MAX_BLOCK}", bytes(buf[pos : pos + 2])
                )
            end = pos + 2 + length
            if end > n:
                return NEED_DATA
            self._pos = end
            data = bytes(buf[pos + 2 : end])
            return ParamBlock(data) if kind is _Kind.PARAMS else ExtParams(data)
        if kind is _Kind.MAXES:
            end = pos + 25
            if end > n:
                return NEED_DATA
            self._pos = end
            return decode_maxes(bytes(buf[pos + 1 : end]))
        if kind is _Kind.HOMEREF:
            end = pos + 13
            if end > n:
                return NEED_DATA
            self._pos = end
            return HomeRef(struct.unpack(">6h", buf[pos + 1 : end]))
        if kind is _Kind.MARKER:
            if n - pos < 2:
                return NEED_DATA
            self._pos = pos + 2
            if buf[pos + 1] != extra:
                self.decode_errors += 1
                return ReplyError(
                    cmd, f"marker {buf[pos + 1]} echoed, {extra} sent", bytes(buf[pos : pos + 2])
                )
            return MarkerEcho(extra)
        self._pos = pos + 1
        if kind is _Kind.MOTION:
            return MotionStarted(extra)
        return Echo(cmd)


__all__ = [
    "AUTOBAUD_RATES",
    "BAUD_CODES",
    "BAUD_CODE_FOR",
    "HOST_TRANSITIONS",
    "LAYOUTS",
    "NEED_DATA",
    "DeviceConnection",
    "DeviceState",
    "HostConnection",
    "HostState",
    "begin_request",
    "build_echo",
    "build_ext_params",
    "build_home_ref",
    "build_marker_echo",
    "build_maxes",
    "build_packet",
    "build_params",
    "build_product_id",
    "build_string_reply",
    "command_byte",
    "command_request",
    "decode_maxes",
    "decode_report_motion",
    "insert_marker_request",
    "packet_size",
    "password_request",
    "report_motion_request",
    "set_baud_request",
    "signon_request",
]
