"""The HCI session's state machine: everything that changes the protocol state lives here.

One state is shared by both ends of the line (after h11's ``_state.py``): the
driver's ``Connection(HOST)`` and the emulator's ``Connection(DEVICE)`` apply
the same table, the host's events when the host sends them and the device's
when the device sends them, whichever end we are. A transition missing from
the table is a protocol error: ``LocalProtocolError`` when we tried to send
it, never on receipt, because the readers only produce what the state
allows (the host's resynchronises on the bit-7 rule instead of failing).

``EVENT_TRIGGERED_TRANSITIONS[role][state][key]`` -> new state, where ``key``
is the event's type, except for the few events whose meaning depends on a
field (:func:`event_key`): END_SESSION's echo, a password command, a password
verdict.
"""

from __future__ import annotations

import enum
from typing import Final

from ._commands import END_SESSION, PASSWORD_ARGUMENTS, PASSWORD_COMMANDS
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
)


class Role(enum.Enum):
    HOST = "host"  # the driver: sends requests, receives replies
    DEVICE = "device"  # the arm (or the emulator): receives requests, sends replies


HOST: Final = Role.HOST
DEVICE: Final = Role.DEVICE


class State(enum.Enum):
    SIGNON = "signon"  # power-up: the device waits for IMMC at a rate it can lock to
    LOCKED = "locked"  # IMMC echoed; BEGIN awaited
    AWAIT_ID = "await_id"  # BEGIN sent; the product id follows
    SESSION = "session"
    STREAMING = "streaming"  # REPORT_MOTION echoed; unsolicited packets follow
    ENDING = "ending"  # END_SESSION sent; its echo ends the session
    PASSWORD = "password"  # a password command sent; its echo, then the password
    VERDICT = "verdict"  # the password sent; the device's one-byte verdict follows
    ARGUMENTS = "arguments"  # the password accepted; the command's arguments follow


class ProtocolError(Exception):
    """Something broke the protocol; see the two subclasses for whose fault it was."""

    def __init__(self, msg: str) -> None:
        if type(self) is ProtocolError:
            raise TypeError("ProtocolError is abstract; raise a subclass")
        super().__init__(msg)


class LocalProtocolError(ProtocolError):
    """We tried to send something the protocol does not allow now."""


class RemoteProtocolError(ProtocolError):
    """The peer did (kept for symmetry: the readers resynchronise rather than raise it)."""


#: Keys of field-dependent events (see :func:`event_key`).
END_ECHO: Final = "Echo(END_SESSION)"
PASSWORD_COMMAND: Final = "ConfigRequest(password command)"
ACCEPTED_WITH_ARGUMENTS: Final = "PasswordReply(accepted, arguments follow)"


def event_key(ev: Event) -> object:
    """The key of ``ev`` in the transition table."""
    t = type(ev)
    if t is Echo and ev.command == END_SESSION:  # type: ignore[attr-defined]
        return END_ECHO
    if t is ConfigRequest and ev.command in PASSWORD_COMMANDS:  # type: ignore[attr-defined]
        return PASSWORD_COMMAND
    if t is PasswordReply and ev.accepted and PASSWORD_ARGUMENTS[ev.command]:  # type: ignore[attr-defined]
        return ACCEPTED_WITH_ARGUMENTS
    return t


_COMMANDS = (StandardRequest, ConfigRequest, SetBaud, InsertMarker, ReportMotion, UnknownCommand)
_REPLIES = (StringReply, Maxes, ParamBlock, ExtParams, HomeRef, StandardPacket, MarkerEcho, Echo)
_REPLIES = (*_REPLIES, ReplyError)


def _to(target: State, *keys: object) -> dict[object, State]:
    return dict.fromkeys(keys, target)


EVENT_TRIGGERED_TRANSITIONS: Final[dict[Role, dict[State, dict[object, State]]]] = {
    HOST: {
        State.SIGNON: _to(State.SIGNON, SignOnAttempt, EndSession),
        State.LOCKED: {Begin: State.AWAIT_ID, **_to(State.SIGNON, SignOnAttempt, EndSession)},
        State.AWAIT_ID: _to(State.SIGNON, SignOnAttempt, EndSession),
        State.SESSION: {
            **_to(State.SESSION, *_COMMANDS),
            PASSWORD_COMMAND: State.PASSWORD,
            EndSession: State.ENDING,
            SignOnAttempt: State.SIGNON,  # starts with END_SESSION: the session is over
        },
        State.STREAMING: {  # any command ends a stream
            **_to(State.SESSION, *_COMMANDS),
            PASSWORD_COMMAND: State.PASSWORD,
            EndSession: State.ENDING,
            SignOnAttempt: State.SIGNON,
        },
        State.ENDING: _to(State.SIGNON, SignOnAttempt, EndSession),
        State.PASSWORD: {PasswordSubmitted: State.VERDICT},
        State.VERDICT: {},
        State.ARGUMENTS: {PasswordArguments: State.SESSION},
    },
    DEVICE: {
        State.SIGNON: {SignOnEcho: State.LOCKED},
        State.LOCKED: {SignOnEcho: State.LOCKED},
        State.AWAIT_ID: _to(State.SESSION, ProductId, ReplyError),
        State.SESSION: {**_to(State.SESSION, *_REPLIES), MotionStarted: State.STREAMING},
        State.STREAMING: {StandardPacket: State.STREAMING},
        State.ENDING: {**_to(State.ENDING, *_REPLIES, MotionStarted), END_ECHO: State.SIGNON},
        State.PASSWORD: {**_to(State.PASSWORD, *_REPLIES)},
        State.VERDICT: {
            ACCEPTED_WITH_ARGUMENTS: State.ARGUMENTS,
            PasswordReply: State.SESSION,
        },
        State.ARGUMENTS: {},
    },
}


def transition(role: Role, state: State, ev: Event) -> State | None:
    """The state after ``role`` sent ``ev`` in ``state``; None if the table has no such move."""
    return EVENT_TRIGGERED_TRANSITIONS[role][state].get(event_key(ev))


__all__ = [
    "DEVICE",
    "EVENT_TRIGGERED_TRANSITIONS",
    "HOST",
    "LocalProtocolError",
    "ProtocolError",
    "RemoteProtocolError",
    "Role",
    "State",
    "event_key",
    "transition",
]
