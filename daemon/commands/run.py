"""``idcmmd run``: the measurement daemon.

Settings come from the TOML file, flags override them; the function only
resolves them and wires the parts (arm connector, Zenoh channels, service
loop, signals). The parts are imported when the command runs, not when the
parser is built, so ``idcmmd --help`` stays fast. Exit status: 0 after
SIGTERM/SIGINT, 2 on a configuration error (with one clear line on stderr);
device faults never end it.
"""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import logging
import os
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..config import (
    DEFAULT_CONFIG_PATH,
    EMULATE_CALIBRATION,
    ConfigError,
    Settings,
    ZenohUnreachable,
    add_zenoh_arguments,
    load_settings,
    open_session,
    zenoh_overrides,
)

if TYPE_CHECKING:
    from ..service import Calibration, Service

log = logging.getLogger(__name__)


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "run",
        help="stream the arm, apply the calibration, publish tips over Zenoh",
        description="The measurement daemon: publishes idcmm/<arm>/{tip,point,status,calibration}.",
    )
    p.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help=f"TOML settings (default {DEFAULT_CONFIG_PATH})",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--port", metavar="URL", help="serial port or pyserial URL of the arm")
    src.add_argument(
        "--emulate",
        action="store_true",
        default=None,
        help="serve an emulated arm (the paper's) on a pseudo-terminal in this process",
    )
    p.add_argument(
        "--calibration",
        metavar="FILE",
        help="calibration file, 'preset:NAME', or 'arm' (the arm's own nominal EEPROM model)",
    )
    p.add_argument("--arm", metavar="NAME", help="the arm's name in the key expressions")
    p.add_argument("--baud", type=int, dest="baudrate", metavar="B", help="serial baud rate")
    p.add_argument("--seed", type=int, help="seed of the emulated arm (with --emulate)")
    add_zenoh_arguments(p)
    p.set_defaults(run=run)


def settings_from(args: argparse.Namespace) -> Settings:
    """Settings for ``args``: file, then flags. Raises ConfigError."""
    overrides: dict[str, Any] = {
        k: v
        for k in ("port", "emulate", "calibration", "arm", "baudrate")
        if (v := getattr(args, k, None)) is not None
    }
    if overrides.get("port"):
        overrides["emulate"] = False
    overrides.update(zenoh_overrides(args))
    settings, _ = load_settings(args.config, overrides)
    return settings


def resolve_calibration(settings: Settings) -> Calibration | None:
    """The calibration to start with (None: taken from the arm at connection)."""
    spec = settings.calibration
    if spec is None:
        if not settings.emulate:
            raise ConfigError(
                "no calibration: set `calibration` in idcmmd.toml or pass --calibration FILE "
                "(or 'arm' to measure with the arm's own uncalibrated nominal model)"
            )
        spec = EMULATE_CALIBRATION
    if spec == "arm":
        return None
    from idcmm.calibration.files import FileFormatError

    from ..service import load_calibration

    try:
        return load_calibration(spec)
    except FileFormatError as exc:
        raise ConfigError(f"calibration refused: {exc}") from None


@contextlib.contextmanager
def emulated_arm(settings: Settings, seed: int | None) -> Iterator[str]:
    """The paper's arm on a pseudo-terminal: nominal Table 1 in EEPROM, true Table 2 joints."""
    from .emulate import build_emulator

    emu = build_emulator("paper", seed=seed, baudrate=settings.baudrate)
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


def zenoh_logs_to_stderr() -> None:
    """Zenoh's Rust logger writes to stdout; the daemon has no use for stdout, so point
    it at stderr, where the service's own log (and the journal) is."""
    import zenoh

    sys.stdout.flush()
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    zenoh.init_log_from_env_or("error")


def serve(settings: Settings, calibration: Calibration | None, url: str) -> int:
    from ..publish import Channels
    from ..sdnotify import Notifier
    from ..service import Service, arm_connector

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
                z = settings.zenoh
                where = ", ".join(z.listen if z.mode != "client" else z.connect) or "-"
                print(
                    f"idcmmd run: arm {url}, calibration "
                    f"{calibration.source if calibration else 'from the arm'}, "
                    f"publishing idcmm/{settings.arm}/ (zenoh {z.mode} on {where})",
                    file=sys.stderr,
                    flush=True,
                )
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


def run(args: argparse.Namespace) -> int:
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1`: where is it stuck?
    try:
        settings = settings_from(args)
        calibration = resolve_calibration(settings)
        if not settings.emulate and not settings.port:
            raise ConfigError("no arm: set `port` in idcmmd.toml, or pass --port URL or --emulate")
        zenoh_logs_to_stderr()
        if settings.emulate:
            with emulated_arm(settings, args.seed) as path:
                return serve(settings, calibration, path)
        return serve(settings, calibration, settings.port or "")
    except ConfigError as exc:
        print(f"idcmmd run: {exc}", file=sys.stderr)
        return 2
