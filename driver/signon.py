"""Sign-on as the SDK does it, and what the driver asks the arm right after (facts sheet §1, §3).

* :func:`lock_on`: ``C5 IMMC`` every 15 ms until the device echoes ``IMMC``.
  The device needs a few attempts to lock onto the baud after power-up or
  END_SESSION (3 to 6), and echoes nothing at a rate it cannot lock to; the
  ``C5`` first ends a session still open. The :class:`~.arm.Arm` signs on with it;
* :func:`probe_reset`: after a silence, was the device reset (power-cycled)?
* :func:`read_info`: the identity strings, GET_MAXES (counts per revolution),
  GET_PARAMS (DH0.5) and, when the comment says "Beta", GET_EXT_PARAMS, into
  an :class:`~.readings.ArmInfo`.

Both sit on a :class:`~.transport.Transport` and the host's codec and own no
state of their own.
"""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING, Protocol, TypeVar

from . import protocol as P
from .errors import ArmProtocolError
from .params import DH05_BLOCK_SIZE, DH05Block
from .protocol import (
    ConfigRequest,
    Event,
    ExtParams,
    Maxes,
    ParamBlock,
    SignOnAttempt,
    SignOnEcho,
    StringReply,
)
from .readings import ArmInfo, ArmStats

if TYPE_CHECKING:  # the type only: no pyserial needed here
    from .transport import Transport

log = logging.getLogger(__name__)

PRODUCT_ID = "MSCR"
DH05_FORMAT = "Format DH0.5"
#: Between two sign-on attempts, and after END_SESSION (the SDK's SIGNON_PAUSE, END_PAUSE).
SIGNON_PAUSE = 0.015
#: How long sign-on keeps trying (the SDK's slow timeout).
SIGNON_TIMEOUT = 3.0
#: Identity strings, in the order they are asked for.
IDENTITY_COMMANDS = (
    ("product_name", P.GET_PROD_NAME),
    ("product_id", P.GET_PROD_ID),
    ("model_name", P.GET_MODEL_NAME),
    ("serial", P.GET_SERNUM),
    ("comment", P.GET_COMMENT),
    ("param_format", P.GET_PRM_FORMAT),
    ("version", P.GET_VERSION),
)
#: How long a reset probe keeps trying to sign on before calling the device dead.
PROBE_TIMEOUT = 0.4
#: How long the probe waits for the GET_PROD_ID reply (six bytes, under 1 ms at 115 200
#: baud) before trying a sign-on: the SDK's fast timeout for a short reply (HCI.md).
PROBE_REPLY_TIMEOUT = 0.1
#: How much of what the line said during sign-on an error message quotes.
HEARD_BYTES = 64

E = TypeVar("E", bound=Event)


def lock_on(
    transport: Transport,
    conn: P.Connection,
    until: float,
    stats: ArmStats,
    heard: bytearray | None = None,
) -> tuple[bool, int]:
    """Sign-on attempts until the ``IMMC`` echo: (whether it came, how many attempts were sent).

    ``until`` is a ``time.monotonic()`` deadline, looked at after each full
    pause (so one attempt is always made). Every byte read goes to ``conn``
    (left in state LOCKED on success) and ``stats.bytes_in``; the first
    :data:`HEARD_BYTES` also into ``heard``.
    """
    conn.start_signon()
    attempts = 0
    while True:
        transport.write(conn.send(SignOnAttempt()))
        attempts += 1
        end = time.monotonic() + SIGNON_PAUSE
        while True:
            data = transport.read(max(0.0, end - time.monotonic()))
            if data:
                stats.bytes_in += len(data)
                if heard is not None:
                    heard += data[: max(0, HEARD_BYTES - len(heard))]
                conn.receive_data(data)
                if isinstance(conn.next_event(), SignOnEcho):
                    return True, attempts
            if time.monotonic() >= end:
                break
        if time.monotonic() >= until:
            return False, attempts


def probe_reset(
    transport: Transport, conn: P.Connection, stats: ArmStats, reply_wait: float
) -> bool:
    """After a silence: is the device in its sign-on state, i.e. was it power-cycled?

    GET_PROD_ID first (a device still in its session answers it within
    ``reply_wait``: not reset); then sign-on attempts for :data:`PROBE_TIMEOUT`,
    which a reset device echoes. Either way the session is over for ``conn``.
    """
    transport.write(conn.send(ConfigRequest(P.GET_PROD_ID)))
    end = time.monotonic() + reply_wait
    while (left := end - time.monotonic()) > 0:
        ev = conn.next_event()
        if isinstance(ev, StringReply):
            return False
        if not isinstance(ev, Event):  # NEED_DATA
            data = transport.read(left)
            stats.bytes_in += len(data)
            conn.receive_data(data)
    locked, _ = lock_on(transport, conn, time.monotonic() + PROBE_TIMEOUT, stats)
    return locked


class Requester(Protocol):
    """Send ``request`` and return the reply of type ``kind`` (``what`` names it in errors)."""

    def __call__(self, request: Event, kind: type[E], what: str) -> E: ...


def read_info(request: Requester, url: str) -> ArmInfo:
    """What the arm is: its identity strings, counts per revolution and DH0.5 block."""
    strings: dict[str, str] = {}
    for name, cmd in IDENTITY_COMMANDS:
        strings[name] = request(ConfigRequest(cmd), StringReply, f"the reply to 0x{cmd:02X}").text
    maxes = request(ConfigRequest(P.GET_MAXES), Maxes, "the GET_MAXES reply")
    cpr = tuple(m + 1 if m else 0 for m in maxes.encoder_max)
    dh05 = None
    if strings["param_format"] == DH05_FORMAT:
        block = request(ConfigRequest(P.GET_PARAMS), ParamBlock, "GET_PARAMS")
        if len(block.data) != DH05_BLOCK_SIZE:
            raise ArmProtocolError(
                f"{url}: GET_PARAMS returned {len(block.data)} bytes; "
                f"{DH05_FORMAT!r} has {DH05_BLOCK_SIZE}"
            )
        beta = None
        if "Beta" in strings["comment"]:
            ext = request(ConfigRequest(P.GET_EXT_PARAMS), ExtParams, "GET_EXT_PARAMS")
            if len(ext.data) != 2:
                raise ArmProtocolError(
                    f"{url}: GET_EXT_PARAMS returned {len(ext.data)} bytes, expected 2"
                )
            beta = ext.data
        dh05 = DH05Block.from_bytes(block.data, beta)
    else:
        log.warning(
            "%s: parameter format %r is not %r; no DH parameters read",
            url,
            strings["param_format"],
            DH05_FORMAT,
        )
    return ArmInfo(
        product_id=strings["product_id"],
        product_name=strings["product_name"],
        model_name=strings["model_name"],
        serial=strings["serial"],
        comment=strings["comment"],
        param_format=strings["param_format"],
        version=strings["version"],
        counts_per_rev=cpr,
        supported_buttons=maxes.buttons_mask,
        dh05=dh05,
    )


__all__ = [
    "DH05_FORMAT",
    "IDENTITY_COMMANDS",
    "PROBE_REPLY_TIMEOUT",
    "PROBE_TIMEOUT",
    "PRODUCT_ID",
    "SIGNON_PAUSE",
    "SIGNON_TIMEOUT",
    "lock_on",
    "probe_reset",
    "read_info",
]
