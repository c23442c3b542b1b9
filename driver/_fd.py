"""Reading a descriptor the way the driver's transports do: one ``poll``, one ``read`` of all there.

Shared by the pyserial transport (where the port has a descriptor) and the
in-memory line; it needs no pyserial. A descriptor that polls readable and
reads empty has hung up (a closed pty, socket or pipe): that is reported as
:class:`~.errors.ArmConnectionError`, the end of file as its cause.
"""

from __future__ import annotations

import os
import select

from .errors import ArmConnectionError

#: The most one read takes: far more than a wake-up ever finds (a second at 115 200 baud).
READ_SIZE = 65536


def hung_up(url: str, fd: int, events: int, how: str) -> ArmConnectionError:
    """The error for a line that hung up (``how`` it showed), its end of file as the cause."""
    err = ArmConnectionError(f"{url!r} {how} (disconnected)")
    err.__cause__ = EOFError(f"end of file on fd {fd}, poll events 0x{events:x}")
    return err


def poll_read(url: str, fd: int, poll: select.poll, max_wait: float) -> bytes:
    """What has arrived on ``fd`` (registered with ``poll``), waiting up to ``max_wait`` s."""
    try:
        ready = poll.poll(max(0.0, max_wait) * 1000.0)
        if not ready:
            return b""
        data = os.read(fd, READ_SIZE)
    except BlockingIOError:
        return b""  # woken for nothing (a signal, a flushed buffer)
    except OSError as exc:
        raise ArmConnectionError(f"reading {url!r} failed: {exc}") from exc
    if not data:
        raise hung_up(url, fd, ready[0][1], "reports data but returned none")
    return data
