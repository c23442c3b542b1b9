"""``idcmmd run``: the measurement daemon.

Settings come from the TOML file, flags override them; this module only
resolves them and hands them to :func:`idcmm.daemon.service.serving.serve`, which
wires the parts (arm connector, Zenoh channels, service loop, signals). The
parts are imported when the command runs, not when the parser is built, so
``idcmmd --help`` stays fast. Exit status: 0 after
SIGTERM/SIGINT, 2 on a configuration error (with one clear line on stderr);
device faults never end it.
"""

from __future__ import annotations

import argparse
import faulthandler
import logging
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from idcmm.daemon.calspec import is_arm
from idcmm.daemon.config import (
    DEFAULT_CONFIG_PATH,
    EMULATE_CALIBRATION,
    ConfigError,
    Settings,
    add_zenoh_arguments,
    endpoints_of,
    load_settings,
    zenoh_overrides,
)

if TYPE_CHECKING:
    from idcmm.daemon.commands import Subparsers
    from idcmm.daemon.service.served import ServedCalibration

log = logging.getLogger(__name__)


def register(subparsers: Subparsers) -> None:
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
    p.add_argument(
        "--tip-uncertainty",
        type=float,
        dest="tip_uncertainty_hz",
        metavar="HZ",
        help="with a calibration that has a covariance, every tip carries u_mm, recomputed HZ "
        "times a second (2 costs no measurable CPU; default 0: off; pedal points always carry it)",
    )
    add_zenoh_arguments(p)
    p.set_defaults(run=run)


def settings_from(args: argparse.Namespace) -> Settings:
    """Settings for ``args``: file, then flags. Raises ConfigError."""
    overrides: dict[str, Any] = {
        k: v
        for k in ("port", "emulate", "calibration", "arm", "baudrate", "tip_uncertainty_hz")
        if (v := getattr(args, k, None)) is not None
    }
    if overrides.get("port"):
        overrides["emulate"] = False
    overrides.update(zenoh_overrides(args))
    settings, _ = load_settings(args.config, overrides)
    return settings


def resolve_calibration(settings: Settings) -> ServedCalibration | None:
    """The calibration to start with (None: taken from the arm at connection)."""
    spec = settings.calibration
    if spec is None:
        if not settings.emulate:
            raise ConfigError(
                "no calibration: set `calibration` in idcmmd.toml or pass --calibration FILE "
                "(or 'arm' to measure with the arm's own uncalibrated nominal model)"
            )
        spec = EMULATE_CALIBRATION
    if is_arm(spec):
        return None
    from idcmm.calibration.fileio import FileFormatError
    from idcmm.daemon.service.served import load_calibration

    try:
        return load_calibration(spec)
    except FileFormatError as exc:
        raise ConfigError(f"calibration refused: {exc}") from None


def banner(settings: Settings, calibration: ServedCalibration | None, url: str) -> None:
    """One line on stderr once the daemon serves: which arm, which calibration, where."""
    print(
        f"idcmmd run: arm {url}, calibration "
        f"{calibration.source if calibration else 'from the arm'}, "
        f"publishing idcmm/{settings.arm}/ ({endpoints_of(settings.zenoh).describe()})",
        file=sys.stderr,
        flush=True,
    )


def run(args: argparse.Namespace) -> int:
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1`: where is it stuck?
    settings = settings_from(args)
    calibration = resolve_calibration(settings)
    if not settings.emulate and not settings.port:
        raise ConfigError("no arm: set `port` in idcmmd.toml, or pass --port URL or --emulate")
    from idcmm.daemon.service.serving import emulated_pty, serve, zenoh_logs_to_stderr

    zenoh_logs_to_stderr()
    if settings.emulate:
        with emulated_pty(settings, args.seed) as path:
            return serve(settings, calibration, path, lambda: banner(settings, calibration, path))
    url = settings.port or ""
    return serve(settings, calibration, url, lambda: banner(settings, calibration, url))
