"""Writers: events to bytes, one function per event type, for either end of the line.

``WRITERS[type(event)](event) -> bytes``. Host events become requests (a
standard command byte goes out with bit 7 clear, as the SDK sends it), device
events become replies. A writer trusts its event (events check their fields
when they are made); what depends on the state is ``Connection.send``'s job.
The ``build_*`` and ``*_request`` helpers keep the byte-level forms callers and
tests state directly.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from typing import Any, Final

from ._commands import (
    BAUD_CODE_FOR,
    BEGIN,
    END_SESSION,
    GET_EXT_PARAMS,
    GET_HOME_REF,
    GET_MAXES,
    GET_PARAMS,
    INSERT_MARKER,
    LAYOUTS,
    PACKET_MARKER,
    REPORT_MOTION,
    SET_BAUD,
    SIGNON,
    SIGNON_ATTEMPT,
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
    ReportMotion,
    SetBaud,
    SignOnAttempt,
    SignOnEcho,
    StandardPacket,
    StandardRequest,
    StringReply,
    UnknownCommand,
)

_MAXES = struct.Struct(">BBH8BB6H")
_REPORT_MOTION = struct.Struct(">BHBB8B6H")
_HOME_REF = struct.Struct(">B6h")


# ------------------------------------------------------------------ replies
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
    return _MAXES.pack(GET_MAXES, buttons_mask, timer_max, *an, extra_bits, *enc)


def build_params(block: bytes) -> bytes:
    """GET_PARAMS: echo, length byte, block."""
    return bytes((GET_PARAMS, len(block))) + block


def build_ext_params(block: bytes) -> bytes:
    """GET_EXT_PARAMS: echo, length byte, block (BETA's 2 bytes)."""
    return bytes((GET_EXT_PARAMS, len(block))) + block


def build_home_ref(values: Sequence[int]) -> bytes:
    return _HOME_REF.pack(GET_HOME_REF, *values)


def build_marker_echo(marker: int) -> bytes:
    return bytes((INSERT_MARKER, marker))


# ----------------------------------------------------------------- requests
def signon_request() -> bytes:
    """One sign-on attempt: END_SESSION, then ``IMMC``."""
    return SIGNON_ATTEMPT


def begin_request() -> bytes:
    return BEGIN


def report_motion_request(
    *,
    delay: int = 0,
    command: int = 0x03,
    button_mask: int = 0,
    analog_thresholds: Sequence[int] = (0,) * 8,
    encoder_thresholds: Sequence[int] = (0,) * 6,
) -> bytes:
    """REPORT_MOTION and its 24 argument bytes (all thresholds 0 = fixed rate)."""
    if command & 0x40:
        raise ValueError(f"REPORT_MOTION needs a standard command byte, got 0x{command:02X}")
    if not 0 <= delay <= 0xFFFF:
        raise ValueError(f"REPORT_MOTION delay must be 0…65535 ticks, got {delay}")
    if len(analog_thresholds) != 8 or len(encoder_thresholds) != 6:
        raise ValueError("REPORT_MOTION takes 8 controller and 6 encoder thresholds")
    ev = ReportMotion.of(
        delay=delay,
        command=command,
        button_mask=button_mask,
        analog_thresholds=analog_thresholds,
        encoder_thresholds=encoder_thresholds,
    )
    return write_report_motion(ev)


def insert_marker_request(marker: int) -> bytes:
    if not 0 <= marker <= 0xFF:
        raise ValueError(f"a marker is one byte, got {marker}")
    return bytes((INSERT_MARKER, marker))


def set_baud_request(baud: int) -> bytes:
    """SET_BAUD for one of the rates the SDK knows (see :data:`BAUD_CODE_FOR`)."""
    return write_set_baud(set_baud_event(baud))


def set_baud_event(baud: int) -> SetBaud:
    """The SET_BAUD event for one of the rates the SDK knows."""
    try:
        return SetBaud(BAUD_CODE_FOR[baud])
    except KeyError:
        raise ValueError(f"baud must be one of {sorted(BAUD_CODE_FOR)}, got {baud}") from None


def password_request(serial: str) -> bytes:
    """The password of a password command: the serial number and a NUL."""
    return serial.encode("latin-1") + b"\0"


# ------------------------------------------------------------------- writers
def write_report_motion(ev: ReportMotion) -> bytes:
    return _REPORT_MOTION.pack(
        REPORT_MOTION,
        ev.delay,
        ev.command & 0x7F,
        ev.button_mask,
        *ev.analog_thresholds,
        *ev.encoder_thresholds,
    )


def write_set_baud(ev: SetBaud) -> bytes:
    return bytes((SET_BAUD, ev.code))


def _maxes(ev: Maxes) -> bytes:
    return _MAXES.pack(
        GET_MAXES, ev.buttons_mask, ev.timer_max, *ev.analog_max, ev.extra_bits, *ev.encoder_max
    )


def _packet(ev: StandardPacket) -> bytes:
    return build_packet(
        ev.command, ev.buttons, ev.encoders, timer=ev.timer or 0, analogs=ev.analogs
    )


WRITERS: Final[dict[type[Event], Callable[[Any], bytes]]] = {
    # host events
    SignOnAttempt: lambda ev: SIGNON_ATTEMPT,
    Begin: lambda ev: BEGIN,
    StandardRequest: lambda ev: bytes((ev.command & 0x7F,)),
    ConfigRequest: lambda ev: bytes((ev.command,)),
    UnknownCommand: lambda ev: bytes((ev.command,)),
    SetBaud: write_set_baud,
    EndSession: lambda ev: bytes((END_SESSION,)),
    InsertMarker: lambda ev: bytes((INSERT_MARKER, ev.marker)),
    ReportMotion: write_report_motion,
    PasswordSubmitted: lambda ev: ev.password + b"\0",
    PasswordArguments: lambda ev: ev.data,
    # device events
    SignOnEcho: lambda ev: SIGNON,
    ProductId: lambda ev: build_product_id(ev.text),
    StringReply: lambda ev: build_string_reply(ev.command, ev.text),
    Maxes: _maxes,
    ParamBlock: lambda ev: build_params(ev.data),
    ExtParams: lambda ev: build_ext_params(ev.data),
    HomeRef: lambda ev: build_home_ref(ev.values),
    StandardPacket: _packet,
    MotionStarted: lambda ev: build_echo(REPORT_MOTION),
    MarkerEcho: lambda ev: build_marker_echo(ev.marker),
    Echo: lambda ev: build_echo(ev.command),
    PasswordReply: lambda ev: b"\xff" if ev.accepted else b"\x00",
}
