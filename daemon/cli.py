"""The ``idcmmd`` command line: one parser, one module per subcommand.

Each subcommand is the module ``idcmm.daemon.commands.<name>``, with
``register(subparsers)`` (adds its parser and sets ``run``) and
``run(args) -> int``. Importing a module only defines things: heavy imports
(zenoh, the solvers) happen inside ``run``, so ``idcmmd --help`` stays fast.

One error path: a command that cannot go on raises
(:mod:`idcmm.daemon.errors`), and :func:`main` prints one line,
``idcmmd COMMAND: why``, and exits with the error's status. Exit status of
every command: 0 done, 1 failed, 2 bad usage, configuration or input (a file
refused on load included), 130 interrupted (Ctrl-C). A closed stdout ends the
output, not the command (:mod:`idcmm.daemon.console`).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from typing import NoReturn

from idcmm.calibration.fileio import FileFormatError
from idcmm.daemon import __version__, console
from idcmm.daemon.errors import CommandError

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
    "check",
    "igtl",
    "ros2",
    "emulate",
    "info",
)


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``idcmmd capture: argument --count: expected …``);
    its subcommands' parsers are of this class too."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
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
    _name_commands(parser)
    return parser


def _name_commands(parser: argparse.ArgumentParser, prefix: str = "idcmmd") -> None:
    """Each (sub)command's name as ``args.command_prog``, the name its errors start with
    (a verb's defaults override its command's, so the innermost name wins). Built from the
    names, not ``prog``, which holds the parent's usage when it has its own."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                sub.set_defaults(command_prog=f"{prefix} {name}")
                _name_commands(sub, f"{prefix} {name}")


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
    with console.guarded():
        setup_logging(args.verbose + getattr(args, "extra_verbosity", 0))
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    """The command, and the one place an error becomes a line on stderr and a status."""
    name = getattr(args, "command_prog", "idcmmd")
    try:
        return int(args.run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except CommandError as exc:
        if exc.usage:
            sys.stderr.write(exc.usage)
        print(f"{name}: {exc}", file=sys.stderr)
        if exc.after:
            print(f"{name}: {exc.after}", file=sys.stderr)
        return exc.exit_status
    except FileFormatError as exc:  # a file refused on load is bad input
        print(f"{name}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
