"""SIGTERM and SIGINT as a request to stop: the one way a long-running command waits.

``with StopSignals() as stop:`` installs handlers that set ``stop.event``
(a :class:`threading.Event`) and call what was registered with
:meth:`StopSignals.on_stop`; ``StopSignals(reload=True)`` also routes SIGHUP
to :meth:`StopSignals.on_reload`. The previous handlers come back on exit.
Handlers only set flags and call those callbacks, which must be as cheap
(Python runs handlers on the main thread, between two bytecodes).
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from types import FrameType, TracebackType
from typing import Any


class StopSignals:
    """SIGTERM/SIGINT set :attr:`event`; SIGHUP (with ``reload``) calls the reload callbacks."""

    def __init__(self, *, reload: bool = False) -> None:
        self.event = threading.Event()
        self._reload = reload
        self._stop_callbacks: list[Callable[[], None]] = []
        self._reload_callbacks: list[Callable[[], None]] = []
        self._old: dict[int, Any] = {}

    def on_stop(self, callback: Callable[[], None]) -> None:
        """Call ``callback`` on a stop signal (at once if one came already)."""
        self._stop_callbacks.append(callback)
        if self.event.is_set():
            callback()

    def on_reload(self, callback: Callable[[], None]) -> None:
        """Call ``callback`` on SIGHUP (with ``reload=True``)."""
        self._reload_callbacks.append(callback)

    def is_set(self) -> bool:
        return self.event.is_set()

    def wait(self, timeout: float | None) -> bool:
        """Wait up to ``timeout`` s for a stop signal; True once one came."""
        return self.event.wait(timeout)

    def _stop(self, signum: int, frame: FrameType | None) -> None:
        self.event.set()
        for callback in self._stop_callbacks:
            callback()

    def _hup(self, signum: int, frame: FrameType | None) -> None:
        for callback in self._reload_callbacks:
            callback()

    def __enter__(self) -> StopSignals:
        wanted: list[tuple[int, Callable[[int, FrameType | None], None]]] = [
            (signal.SIGTERM, self._stop),
            (signal.SIGINT, self._stop),
        ]
        if self._reload:
            wanted.append((signal.SIGHUP, self._hup))
        for sig, handler in wanted:
            self._old[sig] = signal.signal(sig, handler)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        self._old.clear()
