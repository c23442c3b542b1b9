"""``idcmmd calibrate``: the guided calibration and its offline steps.

``idcmmd calibrate [--port URL | --emulate] ...`` runs the technician's guided
flow; ``idcmmd calibrate simulate`` and ``idcmmd calibrate solve`` are the
offline steps (simulated sessions, solving a recorded session). The offline
steps live in ``calibrate_simulate`` and ``calibrate_solve``, each exposing
``register(subparsers)`` for a nested subcommand; ``calibrate_guided`` exposes
``register_guided(parser)`` to add the guided flow's options to ``calibrate``.
"""

from __future__ import annotations

import argparse
from typing import Any

from . import calibrate_guided, calibrate_simulate, calibrate_solve


def _no_flow(args: argparse.Namespace) -> int:
    args.calibrate_parser.print_help()
    return 2


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "calibrate",
        help="calibrate the arm with the two-hole fixture (guided), or simulate / solve",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.set_defaults(func=_no_flow, calibrate_parser=parser)
    calibrate_guided.register_guided(parser)
    nested = parser.add_subparsers(dest="calibrate_command", metavar="STEP")
    for module in (calibrate_simulate, calibrate_solve):
        module.register(nested)
