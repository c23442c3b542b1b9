"""Serving ``idcmmd run``: signals, the Zenoh session, the channels and the service loop.

The command (:mod:`.commands.run`) resolves settings and the calibration;
this module turns them into a running daemon and back: signals are
installed before the Zenoh session is opened (a daemon waiting for its
router stops as promptly as a running one), and everything is closed in
reverse order on the way out.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

from idcmm.daemon.config import ConfigError, Settings, ZenohUnreachable, open_zenoh
from idcmm.daemon.messages import Leaf, key
from idcmm.daemon.sdnotify import Notifier
from idcmm.daemon.signals import StopSignals

if TYPE_CHECKING:
    import zenoh

    from idcmm.daemon.service.served import ServedCalibration

log = logging.getLogger(__name__)


@contextlib.contextmanager
def emulated_pty(settings: Settings, seed: int | None) -> Iterator[str]:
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


class ArmNameTaken(ConfigError):
    """Another daemon publishes this arm's name: two daemons would merge into one stream."""


#: How long the start waits for another daemon's liveliness token of the same arm name.
ALIVE_QUERY_S = 1.0


def check_arm_name_free(session: zenoh.Session, arm: str) -> None:
    """Refuse to start when another daemon on the network already publishes ``arm``.

    Its liveliness token (``idcmm/<arm>/alive``) says it is there; its status
    says which arm it serves, for the message. Two daemons under one name would
    interleave their tips and points into one stream no viewer could untangle.
    """
    for reply in session.liveliness().get(key(arm, Leaf.ALIVE), timeout=ALIVE_QUERY_S):
        if reply.ok is None:
            continue
        other = ""
        for status_reply in session.get(key(arm, Leaf.STATUS), timeout=ALIVE_QUERY_S):
            if status_reply.ok is not None:
                other = _describe_other(status_reply.ok.payload.to_bytes())
                break
        raise ArmNameTaken(
            f"another idcmmd already publishes arm {arm!r} on this Zenoh network{other}; "
            "stop it, or give this one its own name with --arm NAME"
        )


def _describe_other(payload: bytes) -> str:
    """`` (its arm on /dev/ttyUSB0, serial 1234, up 35 s)`` from the other daemon's status."""
    try:
        st = json.loads(payload)
    except ValueError:
        return ""
    if not isinstance(st, dict):
        return ""
    parts = [f"its arm on {st['port']}"] if st.get("port") else []
    serial = (st.get("device") or {}).get("serial")
    if serial:
        parts.append(f"serial {serial}")
    if isinstance(st.get("uptime_s"), int | float):
        parts.append(f"up {st['uptime_s']:.0f} s")
    return f" ({', '.join(parts)})" if parts else ""


def open_when_reachable(
    settings: Settings, signals: StopSignals, notifier: Notifier
) -> zenoh.Session | None:
    """Open the Zenoh session; in client mode, wait (with backoff) for the router.

    A router that is down is not a configuration error: the daemon waits for
    it as it waits for an unplugged arm. Returns None if stopped meanwhile.
    """
    delay = 0.5
    while True:
        try:
            return open_zenoh(settings.zenoh)
        except ZenohUnreachable as exc:
            log.warning("%s; retrying in %.1f s", exc, delay)
        if notifier.watchdog_interval:
            notifier.watchdog()
        if signals.wait(delay):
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
    calibration: ServedCalibration | None,
    url: str,
    on_serving: Callable[[], None] | None = None,
) -> int:
    """Open Zenoh, declare the channels and run the service until SIGTERM/SIGINT; 0 then.

    ``on_serving`` is called once the service is built, before it runs (the
    command line prints its one-line summary there).
    """
    from idcmm.daemon.service.loop import Service, arm_connector
    from idcmm.daemon.service.publish import Channels

    notifier = Notifier()
    with StopSignals(reload=True) as signals:
        session = open_when_reachable(settings, signals, notifier)
        if session is None:
            notifier.close()
            return 0
        try:
            check_arm_name_free(session, settings.arm)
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
                signals.on_stop(service.request_stop)
                signals.on_reload(service.request_reload)
                service.run()
            finally:
                channels.close()
        finally:
            session.close()
            notifier.close()
    log.info("stopped")
    return 0
