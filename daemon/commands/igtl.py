"""``idcmmd igtl``: serve one daemon's stylus to 3D Slicer, PLUS or MITK over OpenIGTLink."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from idcmm.daemon.argtypes import rate_hz, seconds
from idcmm.daemon.config import DEFAULT_ENDPOINT, add_zenoh_arguments, open_zenoh, viewer_settings
from idcmm.daemon.errors import Failure, UsageError

if TYPE_CHECKING:
    from idcmm.daemon.commands import Subparsers

DEFAULT_LISTEN = "127.0.0.1:18944"


def register(subparsers: Subparsers) -> None:
    p = subparsers.add_parser(
        "igtl",
        help="serve the stylus as an OpenIGTLink tracker (3D Slicer, PLUS)",
        description=(
            "Subscribe to a running daemon over Zenoh (connects to "
            f"{DEFAULT_ENDPOINT} by default) and serve OpenIGTLink to any number of "
            "clients: TRANSFORM StylusTipToTracker at --rate, POINT Points (every pedal "
            "point so far, resent whole), STRING Pedal on each press and STRING Status. "
            "In 3D Slicer: OpenIGTLinkIF, a client connection to localhost port 18944."
        ),
        conflict_handler="resolve",  # our --listen is the OpenIGTLink address, not Zenoh's
    )
    add_zenoh_arguments(p)
    p.add_argument("--arm", default="arm0", metavar="NAME", help="arm name (default arm0)")
    p.add_argument(
        "--listen",
        dest="igtl_listen",
        default=DEFAULT_LISTEN,
        metavar="HOST:PORT",
        help=f"OpenIGTLink address to listen on (default {DEFAULT_LISTEN}; 0.0.0.0 for the lab)",
    )
    p.add_argument(
        "--rate",
        type=rate_hz,
        default=60.0,
        metavar="HZ",
        help="at most HZ transforms a second, the newest tip each; 0: every tip (default 60)",
    )
    p.add_argument(
        "--transform-name",
        default="StylusTipToTracker",
        metavar="NAME",
        help="device name of the TRANSFORM (StylusTipToTracker)",
    )
    p.add_argument("--points-name", default="Points", metavar="NAME", help="POINT name (Points)")
    p.add_argument("--pedal-name", default="Pedal", metavar="NAME", help="pedal STRING (Pedal)")
    p.add_argument(
        "--status-name", default="Status", metavar="NAME", help="status STRING name (Status)"
    )
    p.add_argument("--seconds", type=seconds, metavar="S", help="stop after S seconds")
    p.set_defaults(run=run)


def parse_host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT`` or ``[V6]:PORT``."""
    host, sep, port = text.rpartition(":")
    host = host.removeprefix("[").removesuffix("]")
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise ValueError(f"--listen expects HOST:PORT, e.g. {DEFAULT_LISTEN}, got {text!r}")
    return host, int(port)


def run(args: argparse.Namespace) -> int:
    from idcmm.daemon.bridges.fanout import FanOutServer
    from idcmm.daemon.bridges.feed import check_arm_name, run_until_stopped
    from idcmm.daemon.bridges.igtl import IgtlBridge, IgtlNames

    try:
        check_arm_name(args.arm)
        host, port = parse_host_port(args.igtl_listen)
        names = IgtlNames(args.transform_name, args.points_name, args.pedal_name, args.status_name)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    settings = viewer_settings(args)
    try:
        server = FanOutServer(host, port)
    except OSError as exc:
        raise Failure(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    bridge = None
    try:
        session = open_zenoh(settings)
    except BaseException:
        server.close()
        raise
    try:
        server.start()
        bridge = IgtlBridge(session, args.arm, server, rate_hz=args.rate, names=names)
        host, port = server.address
        print(f"OpenIGTLink on {host}:{port} for arm {args.arm} ({bridge.feed.why})", flush=True)

        def failed() -> str | None:
            return f"server failed: {server.exception!r}" if server.exception else None

        why = run_until_stopped(args.seconds, failed)
        if why:
            raise Failure(why)
        return 0
    finally:
        if bridge is not None:
            bridge.close()
        server.close()
        session.close()
