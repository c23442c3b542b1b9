"""``idcmmd emulate``: an emulated arm on a pseudo-terminal or a TCP port.

Prints the path (or ``socket://`` URL) to open on the first line of stdout,
then serves until SIGINT or SIGTERM. ``--preset paper`` (the default) puts the
paper's nominal Table 1 into the EEPROM block (in DH0.5 form) and moves the
joints as the paper's true Table 2 arm would; ``--preset 3dx`` is DAN's real
3DX: its identity strings and block, joints from a virtual arm built from that
block (presets in :mod:`idcmm.daemon.emulated`).
"""

from __future__ import annotations

import argparse
import logging
from typing import TYPE_CHECKING

from idcmm.daemon.errors import Failure, UsageError
from idcmm.daemon.signals import StopSignals

if TYPE_CHECKING:
    from idcmm.daemon.commands import Subparsers

log = logging.getLogger(__name__)

PRESETS = ("paper", "3dx")


def register(subparsers: Subparsers) -> None:
    p = subparsers.add_parser(
        "emulate",
        help="serve an emulated arm on a pseudo-terminal or TCP port",
        description="Serve an emulated MicroScribe arm; prints the path to open, then serves "
        "until SIGINT/SIGTERM.",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--pty", action="store_true", help="serve on a new pseudo-terminal (default)"
    )
    where.add_argument(
        "--tcp", metavar="HOST:PORT", help="serve on a TCP port (socket://HOST:PORT)"
    )
    p.add_argument("--link", metavar="PATH", help="keep a symlink at PATH to the current pty")
    p.add_argument("--preset", choices=PRESETS, default="paper", help="which arm (default paper)")
    p.add_argument("--seed", type=int, help="seed of the virtual arm's motion and the faults")
    p.add_argument("--baud", type=int, default=115200, help="line rate to pace at (default 115200)")
    p.set_defaults(run=run)


def parse_host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (port 0 picks a free one)."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise ValueError(f"--tcp expects HOST:PORT, e.g. 127.0.0.1:4000, got {text!r}")
    return host, int(port)


def run(args: argparse.Namespace) -> int:
    from idcmm.daemon.emulated import build_emulator
    from idcmm.driver.protocol import AUTOBAUD_RATES

    if args.baud not in AUTOBAUD_RATES:
        raise UsageError(f"--baud must be one of {AUTOBAUD_RATES}")
    try:
        tcp = parse_host_port(args.tcp) if args.tcp else None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if tcp and args.link:
        raise UsageError("--link applies to --pty only")
    emu = build_emulator(args.preset, seed=args.seed, baudrate=args.baud)
    with StopSignals() as stop:
        try:
            try:
                if tcp:
                    host, port = emu.serve_tcp(*tcp)
                    address = f"socket://{host}:{port}"
                else:
                    path = emu.serve_pty(args.link)
                    address = args.link or path
            except OSError as exc:
                raise Failure(f"cannot serve: {exc}") from None
            print(address, flush=True)
            log.info("emulated %s arm on %s at %d baud", args.preset, address, args.baud)
            while not stop.wait(0.5):
                if emu.exception is not None:
                    raise Failure(f"emulator failed: {emu.exception!r}")
            return 0
        finally:
            emu.stop()
