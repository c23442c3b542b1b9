"""The ``idcmmd`` command line: one parser, one plain function per subcommand.

Each subcommand lives in a module of its own (``idcmm.daemon.cmd_<name>``)
that exposes ``register(subparsers)``; the module adds its parser and sets
``func`` to a function ``(args) -> int``. Importing a module only defines
things: heavy imports (zenoh, the solvers) happen inside the functions.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from . import __version__

#: Subcommand modules, in the order ``--help`` lists them.
COMMAND_MODULES: tuple[str, ...] = (
    "run",
    "watch",
    "router",
    "calibrate",
    "verify",
    "emulate",
    "info",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="idcmmd",
        description="Driver, measurement daemon and calibration tool for articulated CMM arms.",
    )
    parser.add_argument("--version", action="version", version=f"idcmmd {__version__}")
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output (repeatable)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"{__package__}.cmd_{name}").register(sub)
    return parser


def setup_logging(verbosity: int) -> None:
    level = logging.WARNING - 10 * verbosity if verbosity < 3 else 5
    logging.basicConfig(
        level=max(level, 1), stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s"
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    setup_logging(args.verbose + getattr(args, "extra_verbosity", 0))
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
