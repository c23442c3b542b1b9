"""Serving ``idcmmd run``: signals, the Zenoh session, the channels and the service loop.

The command (:mod:`.commands.run`) resolves settings and the calibration;
this module turns them into a running daemon and back: signals are
installed before the Zenoh session is opened (a daemon waiting for its
router stops as promptly as a running one), and everything is closed in
reverse order on the way out.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

from idcmm.daemon.config import Settings, ZenohUnreachable, open_session

if TYPE_CHECKING:
    from idcmm.daemon.service.loop import Calibration, Service

log = logging.getLogger(__name__)


@contextlib.contextmanager
def emulated_arm(settings: Settings, seed: int | None) -> Iterator[str]:
    """The paper's arm on a pseudo-terminal: nominal Table 1 in EEPROM, true Table 2 joints,
    the serial the guided flows' emulated arm has (so their calibrations fit it)."""
    from idcmm.daemon.emulated import EMULATED_SERIAL, build_emulator

    emu = build_emulator("paper", seed=seed, baudrate=settings.baudrate, serial=EMULATED_SERIAL)
    try:
        path = emu.serve_pty()
        log.info("emulated arm on %s", path)
        yield path
    finally:
        emu.stop()


class Signals:
    """SIGTERM/SIGINT stop, SIGHUP reloads; forwarded to the service once there is one.

    Installed before the Zenoh session is opened, so a daemon still waiting
    for its router stops as promptly as a running one. Restored on exit.
    """

    def __init__(self) -> None:
        self.stop = threading.Event()
        self.service: Service | None = None
        self._old: dict[int, Any] = {}

    def _on_stop(self, *_: object) -> None:
        self.stop.set()
        if self.service is not None:
            self.service.request_stop()

    def _on_hup(self, *_: object) -> None:
        if self.service is not None:
            self.service.request_reload()

    def __enter__(self) -> Signals:
        for sig, h in ((signal.SIGTERM, self._on_stop), (signal.SIGINT, self._on_stop),
                       (signal.SIGHUP, self._on_hup)):  # fmt: skip
            self._old[sig] = signal.signal(sig, h)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, h in self._old.items():
            signal.signal(sig, h)


def open_when_reachable(settings: Settings, signals: Signals, notifier: Any) -> Any:
    """Open the Zenoh session; in client mode, wait (with backoff) for the router.

    A router that is down is not a configuration error: the daemon waits for
    it as it waits for an unplugged arm. Returns None if stopped meanwhile.
    """
    delay = 0.5
    while True:
        try:
            return open_session(settings.zenoh)
        except ZenohUnreachable as exc:
            log.warning("%s; retrying in %.1f s", exc, delay)
        if notifier.watchdog_interval:
            notifier.watchdog()
        if signals.stop.wait(delay):
            return None
        delay = min(2 * delay, 5.0)


#: Zenoh's own log: errors only, and none from the routing tables' bookkeeping: a peer
#: whose declarations the access control refused makes them log "Unknown subscriber" at
#: each undeclare, which no operator can act on. ``RUST_LOG`` replaces this filter.
ZENOH_LOG_FILTER = "error,zenoh::net::routing::hat=off"


def zenoh_logs_to_stderr() -> None:
    """Zenoh's Rust logger writes to stdout; the daemon has no use for stdout, so point
    it at stderr, where the service's own log (and the journal) is, in plain text like
    the daemon's own lines (``NO_COLOR``, which Zenoh's logger honours, unless set)."""
    import zenoh

    sys.stdout.flush()
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    os.environ.setdefault("NO_COLOR", "1")
    zenoh.init_log_from_env_or(ZENOH_LOG_FILTER)


def serve(
    settings: Settings,
    calibration: Calibration | None,
    url: str,
    on_serving: Callable[[], None] | None = None,
) -> int:
    """Open Zenoh, declare the channels and run the service until SIGTERM/SIGINT; 0 then.

    ``on_serving`` is called once the service is built, before it runs (the
    command line prints its one-line summary there).
    """
    from idcmm.daemon.sdnotify import Notifier
    from idcmm.daemon.service.loop import Service, arm_connector
    from idcmm.daemon.service.publish import Channels

    notifier = Notifier()
    with Signals() as signals:
        session = open_when_reachable(settings, signals, notifier)
        if session is None:
            notifier.close()
            return 0
        try:
            channels = Channels(session, settings.arm)
            try:
                service = Service(
                    settings,
                    arm_connector(settings, url),
                    channels,
                    calibration=calibration,
                    port_label=url,
                    notifier=notifier,
                )
                if on_serving is not None:
                    on_serving()
                signals.service = service
                if signals.stop.is_set():
                    service.request_stop()
                service.run()
            finally:
                channels.close()
        finally:
            session.close()
            notifier.close()
    log.info("stopped")
    return 0
