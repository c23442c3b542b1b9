"""Events of the HCI codec: small frozen records, one per thing that crossed the wire.

Device events are what the device says (:class:`StandardPacket`,
:class:`StringReply` …), host events what the host asks for
(:class:`StandardRequest`, :class:`ReportMotion` …). Both ends use the same
classes: the driver sends host events and receives device events, the emulator
the other way round, so the two cannot drift apart.

Every event checks its fields when it is made (after h11): a value that does
not fit the wire is a ``ValueError`` naming the field, before anything is
written. Events the codec's own readers make from bytes are valid by
construction; they skip the checks (:func:`parsed`), which matters for the one
event that comes 720 times a second, :class:`StandardPacket`.
"""

from __future__ import annotations

from collections import namedtuple
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from ._commands import (
    CONFIG_BIT,
    LAST_CONFIG,
    LAYOUTS,
    PACKET_MARKER,
    PASSWORD_ARGUMENTS,
    PASSWORD_COMMANDS,
)

E = TypeVar("E", bound="Event")


class Event:
    """Base of every codec event."""

    __slots__ = ()


def parsed(cls: type[E], *values: Any) -> E:
    """An event the codec decoded itself: its fields are valid by construction, not checked."""
    if issubclass(cls, tuple):
        return tuple.__new__(cls, values)
    ev = object.__new__(cls)
    names: tuple[str, ...] = cls.__slots__
    for name, value in zip(names, values, strict=True):
        object.__setattr__(ev, name, value)
    return ev


def _int(cls: str, name: str, value: object, lo: int, hi: int) -> None:
    if type(value) is not int or not lo <= value <= hi:
        raise ValueError(f"{cls}.{name} must be an integer in {lo}…{hi}, got {value!r}")


def _ints(cls: str, name: str, values: object, n: int | None, lo: int, hi: int) -> None:
    if not isinstance(values, tuple):
        raise ValueError(f"{cls}.{name} must be a tuple, got {type(values).__name__}")
    if n is not None and len(values) != n:
        raise ValueError(f"{cls}.{name} must have {n} values, got {len(values)}")
    for i, v in enumerate(values):
        _int(cls, f"{name}[{i}]", v, lo, hi)


def _bytes(cls: str, name: str, value: object, max_len: int | None = None) -> None:
    if type(value) is not bytes:
        raise ValueError(f"{cls}.{name} must be bytes, got {type(value).__name__}")
    if max_len is not None and len(value) > max_len:
        raise ValueError(f"{cls}.{name} must have at most {max_len} bytes, got {len(value)}")


def _text(cls: str, name: str, value: object) -> None:
    if type(value) is not str:
        raise ValueError(f"{cls}.{name} must be a str, got {type(value).__name__}")
    try:
        data = value.encode("latin-1")
    except UnicodeEncodeError:
        raise ValueError(f"{cls}.{name} must be Latin-1 text, got {value!r}") from None
    if b"\0" in data or len(data) > 64:
        raise ValueError(f"{cls}.{name} must be at most 64 bytes without NUL, got {value!r}")


def _header(cls: str, value: object, *, config: bool) -> None:
    """A reply header / request command as events carry it: bit 7 set."""
    _int(cls, "command", value, 0x80, 0xFF)
    assert isinstance(value, int)
    if bool(value & CONFIG_BIT) != config:
        kind = "config" if config else "standard"
        raise ValueError(f"{cls}.command must be a {kind} command, got 0x{value:02X}")


# ----------------------------------------------------------------- device events
@dataclass(frozen=True, slots=True)
class SignOnEcho(Event):
    """The device locked onto the baud rate and echoed ``IMMC``."""


@dataclass(frozen=True, slots=True)
class ProductId(Event):
    """The NUL-terminated product id sent in reply to ``BEGIN`` (``MSCR`` on a MicroScribe)."""

    text: str

    def __post_init__(self) -> None:
        _text("ProductId", "text", self.text)


@dataclass(frozen=True, slots=True)
class StringReply(Event):
    """A NUL-terminated string answering GET_PROD_NAME … GET_VERSION (0xC8–0xCE)."""

    command: int
    text: str

    def __post_init__(self) -> None:
        _int("StringReply", "command", self.command, 0xC8, 0xCE)
        _text("StringReply", "text", self.text)


@dataclass(frozen=True, slots=True)
class Maxes(Event):
    """GET_MAXES: supported buttons, timer maximum, controller full scales, encoder maxima."""

    buttons_mask: int
    timer_max: int
    analog_max: tuple[int, ...]
    extra_bits: int
    encoder_max: tuple[int, ...]

    def __post_init__(self) -> None:
        _int("Maxes", "buttons_mask", self.buttons_mask, 0, 0xFF)
        _int("Maxes", "timer_max", self.timer_max, 0, 0xFFFF)
        _ints("Maxes", "analog_max", self.analog_max, 8, 0, 0xFF)
        _int("Maxes", "extra_bits", self.extra_bits, 0, 0xFF)
        _ints("Maxes", "encoder_max", self.encoder_max, 6, 0, 0xFFFF)


@dataclass(frozen=True, slots=True)
class ParamBlock(Event):
    """GET_PARAMS: the raw parameter block (36 bytes for "Format DH0.5")."""

    data: bytes

    def __post_init__(self) -> None:
        _bytes("ParamBlock", "data", self.data, 0xFF)


@dataclass(frozen=True, slots=True)
class ExtParams(Event):
    """GET_EXT_PARAMS: the raw extension block (BETA's 2 bytes)."""

    data: bytes

    def __post_init__(self) -> None:
        _bytes("ExtParams", "data", self.data, 0xFF)


@dataclass(frozen=True, slots=True)
class HomeRef(Event):
    """GET_HOME_REF: six big-endian int16 values."""

    values: tuple[int, ...]

    def __post_init__(self) -> None:
        _ints("HomeRef", "values", self.values, 6, -32768, 32767)


class StandardPacket(
    namedtuple("StandardPacket", ("command", "buttons", "timer", "analogs", "encoders")), Event
):
    """One data packet: header (command | 0x80), buttons, optional timer, analogs, encoders.

    Made by hand (the emulator's replies) the fields are checked against the
    header's layout: as many analogs and encoders as it asks for, a timer
    exactly when it asks for one, 7-bit buttons, 14-bit timer and counts,
    8-bit controllers. A named tuple rather than a dataclass: it is the event
    that comes 720 times a second, and a tuple is made in a fraction of the time.
    """

    __slots__ = ()
    command: int
    buttons: int
    timer: int | None
    analogs: tuple[int, ...]
    encoders: tuple[int, ...]

    def __new__(
        cls,
        command: int,
        buttons: int,
        timer: int | None,
        analogs: tuple[int, ...],
        encoders: tuple[int, ...],
    ) -> StandardPacket:
        _header("StandardPacket", command, config=False)
        _, has_timer, n_an, _, n_enc = LAYOUTS[command & 0x3F]
        _int("StandardPacket", "buttons", buttons, 0, 0x7F)
        if has_timer:
            _int("StandardPacket", "timer", timer, 0, 0x3FFF)
        elif timer is not None:
            raise ValueError(
                f"StandardPacket.timer must be None: header 0x{command:02X} has no timer"
            )
        _ints("StandardPacket", "analogs", analogs, n_an, 0, 0xFF)
        _ints("StandardPacket", "encoders", encoders, n_enc, 0, 0x3FFF)
        return tuple.__new__(cls, (command, buttons, timer, analogs, encoders))


@dataclass(frozen=True, slots=True)
class MotionStarted(Event):
    """The REPORT_MOTION echo: unsolicited packets of ``command`` follow."""

    command: int

    def __post_init__(self) -> None:
        _header("MotionStarted", self.command, config=False)


@dataclass(frozen=True, slots=True)
class MarkerEcho(Event):
    """INSERT_MARKER's echo (``D2 m``)."""

    marker: int

    def __post_init__(self) -> None:
        _int("MarkerEcho", "marker", self.marker, 0, 0xFF)


@dataclass(frozen=True, slots=True)
class Echo(Event):
    """A config command whose only reply is its echo (HOME_POS, SET_BAUD, END_SESSION …)."""

    command: int

    def __post_init__(self) -> None:
        _header("Echo", self.command, config=True)


@dataclass(frozen=True, slots=True)
class PasswordReply(Event):
    """The one byte after a password: 0xFF means accepted."""

    command: int
    accepted: bool

    def __post_init__(self) -> None:
        if self.command not in PASSWORD_COMMANDS:
            raise ValueError(
                f"PasswordReply.command must be a password command, got {self.command!r}"
            )
        if type(self.accepted) is not bool:
            raise ValueError(f"PasswordReply.accepted must be a bool, got {self.accepted!r}")


@dataclass(frozen=True, slots=True)
class ReplyError(Event):
    """A reply that started but cannot be decoded (too long, wrong length byte …)."""

    command: int | None
    reason: str
    data: bytes


# ------------------------------------------------------------------- host events
@dataclass(frozen=True, slots=True)
class SignOnAttempt(Event):
    """One sign-on attempt: END_SESSION and ``IMMC`` (the device sees the ``IMMC``)."""


@dataclass(frozen=True, slots=True)
class Begin(Event):
    """``BEGIN`` after the ``IMMC`` echo: the device answers with its product id."""


@dataclass(frozen=True, slots=True)
class StandardRequest(Event):
    """A standard command byte (bit 6 clear); ``command`` has bit 7 set, as the reply's header."""

    command: int

    def __post_init__(self) -> None:
        _header("StandardRequest", self.command, config=False)


@dataclass(frozen=True, slots=True)
class ConfigRequest(Event):
    """A config command without arguments (or the start of a password flow)."""

    command: int

    def __post_init__(self) -> None:
        _int("ConfigRequest", "command", self.command, 0xC0, LAST_CONFIG)
        if self.command in (0xC4, 0xC5, 0xCF, 0xD2):
            raise ValueError(
                f"ConfigRequest.command 0x{self.command:02X} has its own event "
                "(SetBaud, EndSession, ReportMotion, InsertMarker)"
            )


@dataclass(frozen=True, slots=True)
class UnknownCommand(Event):
    """A config code past 0xD3: a MicroScribe does not answer it."""

    command: int

    def __post_init__(self) -> None:
        _int("UnknownCommand", "command", self.command, LAST_CONFIG + 1, 0xFF)


@dataclass(frozen=True, slots=True)
class SetBaud(Event):
    """SET_BAUD with its 68HC11 BAUD-register code."""

    code: int

    def __post_init__(self) -> None:
        _int("SetBaud", "code", self.code, 0, 0xFF)


@dataclass(frozen=True, slots=True)
class EndSession(Event):
    """END_SESSION (0xC5, or 'E'): echo, then back to sign-on state."""


@dataclass(frozen=True, slots=True)
class InsertMarker(Event):
    """INSERT_MARKER with its marker byte."""

    marker: int

    def __post_init__(self) -> None:
        _int("InsertMarker", "marker", self.marker, 0, 0xFF)


@dataclass(frozen=True, slots=True)
class ReportMotion(Event):
    """REPORT_MOTION's 24 argument bytes: delay (ticks), command, triggers.

    ``command`` is the streamed packets' header (bit 7 set). A device decodes
    what arrived, a config byte in the command field included (it then ignores
    the request); a host may only send a standard one, which ``Connection``
    checks when it is sent.
    """

    delay: int
    command: int
    button_mask: int
    analog_thresholds: tuple[int, ...]
    encoder_thresholds: tuple[int, ...]

    def __post_init__(self) -> None:
        _int("ReportMotion", "delay", self.delay, 0, 0xFFFF)
        _int("ReportMotion", "command", self.command, 0x80, 0xFF)
        _int("ReportMotion", "button_mask", self.button_mask, 0, 0x7F)
        _ints("ReportMotion", "analog_thresholds", self.analog_thresholds, 8, 0, 0xFF)
        _ints("ReportMotion", "encoder_thresholds", self.encoder_thresholds, 6, 0, 0xFFFF)

    @property
    def fixed_rate(self) -> bool:
        """True when every byte after the command byte is zero: packets at a fixed rate."""
        return not (self.button_mask or any(self.analog_thresholds) or any(self.encoder_thresholds))

    @classmethod
    def of(
        cls,
        *,
        delay: int = 0,
        command: int = 0x03,
        button_mask: int = 0,
        analog_thresholds: Sequence[int] = (0,) * 8,
        encoder_thresholds: Sequence[int] = (0,) * 6,
    ) -> ReportMotion:
        """The request as a host states it (command with or without bit 7)."""
        return cls(
            delay,
            command | PACKET_MARKER,
            button_mask,
            tuple(analog_thresholds),
            tuple(encoder_thresholds),
        )


@dataclass(frozen=True, slots=True)
class PasswordSubmitted(Event):
    """The host sent the password (serial number) of a password command."""

    command: int
    password: bytes

    def __post_init__(self) -> None:
        if self.command not in PASSWORD_COMMANDS:
            raise ValueError(
                f"PasswordSubmitted.command must be a password command, got {self.command!r}"
            )
        _bytes("PasswordSubmitted", "password", self.password, 64)
        if b"\0" in self.password:
            raise ValueError("PasswordSubmitted.password must not contain NUL")


@dataclass(frozen=True, slots=True)
class PasswordRunaway(Event):
    """The host's password ran past 64 bytes with no NUL: the device drops the password flow.

    Only ever received (the device's reader makes it of the bytes it dropped);
    nothing sends it.
    """


@dataclass(frozen=True, slots=True)
class PasswordArguments(Event):
    """The argument bytes that follow an accepted password."""

    command: int
    data: bytes

    def __post_init__(self) -> None:
        need = PASSWORD_ARGUMENTS.get(self.command)
        if need is None:
            raise ValueError(
                f"PasswordArguments.command must be a password command, got {self.command!r}"
            )
        _bytes("PasswordArguments", "data", self.data)
        if len(self.data) != need:
            raise ValueError(
                f"PasswordArguments.data must have {need} bytes for 0x{self.command:02X}, "
                f"got {len(self.data)}"
            )


__all__ = [
    "Begin",
    "ConfigRequest",
    "Echo",
    "EndSession",
    "Event",
    "ExtParams",
    "HomeRef",
    "InsertMarker",
    "MarkerEcho",
    "Maxes",
    "MotionStarted",
    "ParamBlock",
    "PasswordArguments",
    "PasswordReply",
    "PasswordRunaway",
    "PasswordSubmitted",
    "ProductId",
    "ReplyError",
    "ReportMotion",
    "SetBaud",
    "SignOnAttempt",
    "SignOnEcho",
    "StandardPacket",
    "StandardRequest",
    "StringReply",
    "UnknownCommand",
    "parsed",
]
