"""Command-line options shared by the guided bench commands (calibrate, verify, probe pivot).

They connect to an arm the same way and take readings with the same still
window, so they declare those options once here. Plain argparse only: the
command modules import this while the parser is built.
"""

from __future__ import annotations

from typing import Any


def add_arm_options(parser: Any, *, emulate_help: str) -> None:
    """``--port | --emulate``, ``--baud``, ``--emulate-serial``, ``--home`` on a parser or group."""
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--port", metavar="URL", help="the arm's serial port or pyserial URL")
    where.add_argument("--emulate", action="store_true", help=emulate_help)
    parser.add_argument("--baud", type=int, default=115200, metavar="B", help="baud rate (115200)")
    parser.add_argument(
        "--emulate-serial", metavar="SERIAL", help="the emulated arm's serial (EMU-PAPER)"
    )
    parser.add_argument(
        "--home", action="store_true", help="send HOME_POS first (the arm sits in its home rest)"
    )


def add_still_options(parser: Any) -> None:
    """``--window-s`` and ``--max-spread-deg``: when a pedal press counts as still."""
    parser.add_argument(
        "--window-s",
        type=float,
        metavar="S",
        help="still window before a press, seconds (0.25; 0.1 emulated)",
    )
    parser.add_argument(
        "--max-spread-deg",
        type=float,
        default=0.05,
        metavar="DEG",
        help="largest joint motion allowed in the still window, degrees (0.05)",
    )
