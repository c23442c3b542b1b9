"""Opening the arm without holding up a stop.

A sign-on to an arm that does not answer lasts the driver's sign-on timeout
(3 s); a stop asked meanwhile must not wait for it. :func:`open_unless_stopped`
runs the connector on a thread of its own and returns None as soon as a stop
is asked; an arm that opens after that is closed by the attempt itself.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable
from typing import TypeVar

from idcmm.driver.errors import ArmError

#: How often a connection attempt in progress looks for a stop request.
STOP_POLL_S = 0.05

A = TypeVar("A")


def open_unless_stopped(connect: Callable[[], A], stop: threading.Event) -> A | None:
    """``connect()``, or None once ``stop`` is set first; its exception is raised here."""
    lock = threading.Lock()
    done = threading.Event()
    abandoned = False
    outcome: list[A | BaseException] = []

    def attempt() -> None:
        result: A | BaseException
        try:
            result = connect()
        except BaseException as exc:
            result = exc
        with lock:
            if not abandoned:
                outcome.append(result)
                done.set()
                return
        close = getattr(result, "close", None)
        if not isinstance(result, BaseException) and close is not None:
            with contextlib.suppress(ArmError, OSError):
                close()

    threading.Thread(target=attempt, name="idcmm-connect", daemon=True).start()
    while not done.wait(STOP_POLL_S):
        if stop.is_set():
            with lock:
                if not done.is_set():
                    abandoned = True
                    return None
    result = outcome[0]
    if isinstance(result, BaseException):
        raise result
    return result
