"""``idcmmd router``: a Zenoh router for a lab without ``zenohd``.

eclipse-zenoh opens a session in router mode; that is all a router is. Daemons
and viewers behind it run in client mode (``--mode client --connect
tcp/<router>:7447``): a 1.x router does not forward between peers that do
not listen. A real ``zenohd`` on the same endpoint works the same.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from typing import Any

from idcmm.daemon.config import (
    DEFAULT_ENDPOINT,
    ConfigError,
    ZenohSettings,
    add_zenoh_arguments,
    open_session,
    zenoh_settings_from,
)
from idcmm.daemon.sdnotify import Notifier


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "router",
        help="run a Zenoh router (for daemons and viewers in client mode)",
        description=f"A Zenoh router; listens on {DEFAULT_ENDPOINT} unless told otherwise.",
    )
    add_zenoh_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    try:
        defaults = ZenohSettings(mode="router", listen=[DEFAULT_ENDPOINT], connect=[])
        settings = zenoh_settings_from(args, defaults)
        if settings.mode != "router":
            raise ConfigError("--mode: `idcmmd router` runs in router mode only")
        session = open_session(settings)
    except ConfigError as exc:
        print(f"idcmmd router: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGTERM, signal.SIGINT)}
    notifier = Notifier()
    try:
        where = ", ".join(settings.listen)
        print(
            f"idcmmd router: zenoh router {session.zid()} on {where}", file=sys.stderr, flush=True
        )
        notifier.ready(f"router listening on {where}")
        while not stop.wait(notifier.watchdog_interval or 3600.0):
            notifier.watchdog()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        notifier.stopping()
        notifier.close()
        session.close()
    return 0
