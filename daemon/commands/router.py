"""``idcmmd router``: a Zenoh router for a lab without ``zenohd``.

eclipse-zenoh opens a session in router mode; that is all a router is. Daemons
and viewers behind it run in client mode (``--mode client --connect
tcp/<router>:7447``): a 1.x router does not forward between peers that do
not listen. A real ``zenohd`` on the same endpoint works the same.
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from idcmm.daemon.config import (
    DEFAULT_ENDPOINT,
    ConfigError,
    ZenohMode,
    ZenohSettings,
    add_zenoh_arguments,
    endpoints_of,
    open_zenoh,
    zenoh_settings_from,
)
from idcmm.daemon.sdnotify import Notifier
from idcmm.daemon.signals import StopSignals

if TYPE_CHECKING:
    from idcmm.daemon.commands import Subparsers


def register(subparsers: Subparsers) -> None:
    p = subparsers.add_parser(
        "router",
        help="run a Zenoh router (for daemons and viewers in client mode)",
        description=f"A Zenoh router; listens on {DEFAULT_ENDPOINT} unless told otherwise.",
    )
    add_zenoh_arguments(p, modes=(ZenohMode.ROUTER,))
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    defaults = ZenohSettings(mode=ZenohMode.ROUTER, listen=[DEFAULT_ENDPOINT], connect=[])
    settings = zenoh_settings_from(args, defaults)
    if settings.mode is not ZenohMode.ROUTER:  # a JSON5 file cannot make it another
        raise ConfigError("--mode: `idcmmd router` runs in router mode only")
    notifier = Notifier()
    with StopSignals() as stop:
        session = open_zenoh(settings)
        try:
            where = ", ".join(endpoints_of(settings).listen)
            print(
                f"idcmmd router: zenoh router {session.zid()} on {where}",
                file=sys.stderr,
                flush=True,
            )
            notifier.ready(f"router listening on {where}")
            while not stop.wait(notifier.watchdog_interval or 3600.0):
                notifier.watchdog()
        finally:
            notifier.stopping()
            notifier.close()
            session.close()
    return 0
