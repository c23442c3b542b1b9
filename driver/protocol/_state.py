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
    """Something broke the protocol (the base of :class:`LocalProtocolError`).

    Only our own end can: what the peer sends never raises, the readers
    resynchronise instead (h11's ``RemoteProtocolError`` has no counterpart).
    """


class LocalProtocolError(ProtocolError):
    """We tried to send something the protocol does not allow now."""


class FieldKey(enum.Enum):
    """Table keys of the events whose move depends on a field (see :func:`event_key`)."""

    END_ECHO = "Echo(END_SESSION)"
    PASSWORD_COMMAND = "ConfigRequest(password command)"
    ACCEPTED_WITH_ARGUMENTS = "PasswordReply(accepted, arguments follow)"


END_ECHO: Final = FieldKey.END_ECHO
PASSWORD_COMMAND: Final = FieldKey.PASSWORD_COMMAND
ACCEPTED_WITH_ARGUMENTS: Final = FieldKey.ACCEPTED_WITH_ARGUMENTS
#: A key of the transition table: an event type, or a field-dependent key.
Key = type[Event] | FieldKey


def event_key(ev: Event) -> Key:
    """The key of ``ev`` in the transition table."""
    if isinstance(ev, Echo) and ev.command == END_SESSION:
        return END_ECHO
    if isinstance(ev, ConfigRequest) and ev.command in PASSWORD_COMMANDS:
        return PASSWORD_COMMAND
    if isinstance(ev, PasswordReply) and ev.accepted and PASSWORD_ARGUMENTS[ev.command]:
        return ACCEPTED_WITH_ARGUMENTS
    return type(ev)


_COMMANDS = (StandardRequest, ConfigRequest, SetBaud, InsertMarker, ReportMotion, UnknownCommand)
_REPLIES = (
    *(StringReply, Maxes, ParamBlock, ExtParams, HomeRef, StandardPacket, MarkerEcho, Echo),
    ReplyError,
)


def _to(target: State, *keys: Key) -> dict[Key, State]:
    return dict.fromkeys(keys, target)


EVENT_TRIGGERED_TRANSITIONS: Final[dict[Role, dict[State, dict[Key, State]]]] = {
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
        State.PASSWORD: {PasswordSubmitted: State.VERDICT, PasswordRunaway: State.SESSION},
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
    "FieldKey",
    "LocalProtocolError",
    "ProtocolError",
    "Role",
    "State",
    "event_key",
    "transition",
]
