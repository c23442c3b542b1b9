"""The ``idcmmd`` command line: one parser, one module per subcommand.

Each subcommand is the module ``idcmm.daemon.commands.<name>``, with
``register(subparsers)`` (adds its parser and sets ``run``) and
``run(args) -> int``. Importing a module only defines things: heavy imports
(zenoh, the solvers) happen inside ``run``, so ``idcmmd --help`` stays fast.
Exit status of every command: 0 done, 1 failed, 2 bad usage or configuration,
130 interrupted (Ctrl-C).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from idcmm.daemon import __version__

#: Subcommand modules of :mod:`idcmm.daemon.commands`, in the order ``--help`` lists them.
COMMANDS: tuple[str, ...] = (
    "run",
    "watch",
    "capture",
    "frame",
    "fit",
    "reprocess",
    "probe",
    "router",
    "calibrate",
    "verify",
    "igtl",
    "ros2",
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
    for name in COMMANDS:
        importlib.import_module(f"{__package__}.commands.{name}").register(sub)
    return parser


def setup_logging(verbosity: int) -> None:
    level = logging.WARNING - 10 * verbosity if verbosity < 3 else 5
    logging.basicConfig(
        level=max(level, 1), stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s"
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "run", None):
        parser.print_help()
        return 2
    setup_logging(args.verbose + getattr(args, "extra_verbosity", 0))
    try:
        return int(args.run(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
