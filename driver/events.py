"""Events of the HCI codec: small frozen records, one per thing that crossed the wire.

Host-side events are what the device said (``StandardPacket``, ``StringReply``
…); device-side events are what the host asked for (``StandardRequest``,
``ReportMotion`` …). Both sides share this module so the emulator and the
driver cannot drift apart. The per-packet event, :class:`StandardPacket`, has
slots and no validation so the daemon's hot path stays cheap; the rarer ones
check their fields.
"""

from __future__ import annotations

from dataclasses import dataclass


class Event:
    """Base of every codec event."""

    __slots__ = ()


# ----------------------------------------------------------------------- host side
@dataclass(frozen=True, slots=True)
class SignOnEcho(Event):
    """The device locked onto the baud rate and echoed ``IMMC``."""


@dataclass(frozen=True, slots=True)
class ProductId(Event):
    """The NUL-terminated product id sent in reply to ``BEGIN`` (``MSCR`` on a MicroScribe)."""

    text: str


@dataclass(frozen=True, slots=True)
class StringReply(Event):
    """A NUL-terminated string answering GET_PROD_NAME … GET_VERSION (0xC8–0xCE)."""

    command: int
    text: str


@dataclass(frozen=True, slots=True)
class Maxes(Event):
    """GET_MAXES: supported buttons, timer maximum, controller full scales, encoder maxima."""

    buttons_mask: int
    timer_max: int
    analog_max: tuple[int, ...]
    extra_bits: int
    encoder_max: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class ParamBlock(Event):
    """GET_PARAMS: the raw parameter block (36 bytes for "Format DH0.5")."""

    data: bytes


@dataclass(frozen=True, slots=True)
class ExtParams(Event):
    """GET_EXT_PARAMS: the raw extension block (BETA's 2 bytes)."""

    data: bytes


@dataclass(frozen=True, slots=True)
class HomeRef(Event):
    """GET_HOME_REF: six big-endian int16 values."""

    values: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class StandardPacket(Event):
    """One data packet: header (command | 0x80), buttons, optional timer, analogs, encoders."""

    command: int
    buttons: int
    timer: int | None
    analogs: tuple[int, ...]
    encoders: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class MotionStarted(Event):
    """The REPORT_MOTION echo: unsolicited packets of ``command`` follow."""

    command: int


@dataclass(frozen=True, slots=True)
class MarkerEcho(Event):
    """INSERT_MARKER's echo (``D2 m``)."""

    marker: int


@dataclass(frozen=True, slots=True)
class Echo(Event):
    """A config command whose only reply is its echo (HOME_POS, SET_BAUD, END_SESSION …)."""

    command: int


@dataclass(frozen=True, slots=True)
class PasswordReply(Event):
    """The one byte after a password: 0xFF means accepted."""

    command: int
    accepted: bool


@dataclass(frozen=True, slots=True)
class ReplyError(Event):
    """A reply that started but cannot be decoded (too long, wrong length byte …)."""

    command: int | None
    reason: str
    data: bytes


# --------------------------------------------------------------------- device side
@dataclass(frozen=True, slots=True)
class SignOnAttempt(Event):
    """The host sent ``IMMC`` while the device was waiting for sign-on."""


@dataclass(frozen=True, slots=True)
class Begin(Event):
    """The host sent ``BEGIN`` after the ``IMMC`` echo."""


@dataclass(frozen=True, slots=True)
class StandardRequest(Event):
    """A standard command byte (bit 6 clear); ``command`` has bit 7 set, as the reply's header."""

    command: int


@dataclass(frozen=True, slots=True)
class ConfigRequest(Event):
    """A config command without arguments (or the start of a password flow)."""

    command: int


@dataclass(frozen=True, slots=True)
class UnknownCommand(Event):
    """A config code past 0xD3: a MicroScribe does not answer it."""

    command: int


@dataclass(frozen=True, slots=True)
class SetBaud(Event):
    """SET_BAUD with its 68HC11 BAUD-register code."""

    code: int


@dataclass(frozen=True, slots=True)
class EndSession(Event):
    """END_SESSION (0xC5, or 'E'): echo, then back to sign-on state."""


@dataclass(frozen=True, slots=True)
class InsertMarker(Event):
    """INSERT_MARKER with its marker byte."""

    marker: int


@dataclass(frozen=True, slots=True)
class ReportMotion(Event):
    """REPORT_MOTION's 24 argument bytes, decoded (as received: the builder validates)."""

    delay: int
    command: int
    button_mask: int
    analog_thresholds: tuple[int, ...]
    encoder_thresholds: tuple[int, ...]

    @property
    def fixed_rate(self) -> bool:
        """True when every byte after the command byte is zero: packets at a fixed rate."""
        return not (self.button_mask or any(self.analog_thresholds) or any(self.encoder_thresholds))


@dataclass(frozen=True, slots=True)
class PasswordSubmitted(Event):
    """The host sent the password (serial number) of a password command."""

    command: int
    password: bytes


@dataclass(frozen=True, slots=True)
class PasswordArguments(Event):
    """The argument bytes that follow an accepted password."""

    command: int
    data: bytes
