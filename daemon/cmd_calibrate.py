"""``idcmmd calibrate``: the guided calibration and its offline steps.

``idcmmd calibrate [--port URL | --emulate] ...`` runs the technician's guided
flow; ``idcmmd calibrate simulate`` and ``idcmmd calibrate solve`` are the
offline steps (simulated sessions, solving a recorded session). Each lives in
a module ``idcmm.daemon.calibrate_<name>`` exposing ``register(subparsers)``
for a nested subcommand; the guided flow's module, ``calibrate_guided``,
exposes ``register_guided(parser)`` to add its options to ``calibrate`` itself.
"""

from __future__ import annotations

import argparse
import importlib
from typing import Any

NESTED: tuple[str, ...] = ("simulate", "solve")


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
    try:
        guided = importlib.import_module(f"{__package__}.calibrate_guided")
    except ModuleNotFoundError as exc:
        if exc.name != f"{__package__}.calibrate_guided":
            raise
    else:
        guided.register_guided(parser)
    nested = parser.add_subparsers(dest="calibrate_command", metavar="STEP")
    for name in NESTED:
        try:
            module = importlib.import_module(f"{__package__}.calibrate_{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__package__}.calibrate_{name}":
                raise
            continue
        module.register(nested)
