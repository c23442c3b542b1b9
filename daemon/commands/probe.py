"""``idcmmd probe``: the stylus; ``probe pivot`` finds a new stylus's tip offset.

Argument handling only; the guided pivot lives in
:mod:`idcmm.daemon.bench.pivot_flow`, imported when the command runs.
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from idcmm.daemon.argtypes import number, positive_mm
from idcmm.daemon.bench.options import (
    PivotOptions,
    add_arm_options,
    add_still_options,
    require_arm,
)
from idcmm.daemon.errors import UsageError

if TYPE_CHECKING:
    from idcmm.daemon.commands import Subparsers

#: The pivot's defaults, shown and used by the command line (one source).
PIVOT = PivotOptions()

PIVOT_DESCRIPTION = """\
Find the tip offset of a new stylus by pivoting: put its tip in a conical seat
and swing the arm through the prompted articulations (at least 20 readings,
tilted at least 20° in two directions), a still pedal press each. The arm's
kinematics are those of --calibration; only the tip is estimated, by least
squares for the tip and the seat together. Prints the tip, its uncertainty,
the residuals (RMS and maximum) and writes --out: the calibration with only
tip_mm changed, its provenance saying so. --install puts it where the daemon
reads it (atomically; the old file is kept as .bak).

Every reading is saved before the next prompt: an interrupted run continues
with --resume SESSION and the arm; --resume SESSION alone solves a complete
session again (another --calibration, --min-spread, --out).

Exit status: 0 done, 1 the pivot was refused (too narrow a swing, too large
residuals), 2 bad input or no arm, 130 interrupted.
"""


def register(subparsers: Subparsers) -> None:
    p = subparsers.add_parser(
        "probe",
        help="stylus tools: find a new stylus's tip offset by pivoting",
        description="Stylus tools.",
    )
    p.set_defaults(run=run)
    verbs = p.add_subparsers(dest="probe_command", metavar="VERB")
    v = verbs.add_parser(
        "pivot",
        help="find a new stylus's tip offset by swinging it about a conical seat",
        description=PIVOT_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arm_options(
        v, emulate_help="an emulated paper arm whose virtual operator follows the prompts"
    )
    v.add_argument(
        "--calibration",
        metavar="CAL",
        help="the arm's calibration (file or preset:NAME) whose kinematics are used; default: "
        "the installed one (emulated: the emulated arm's own)",
    )
    v.add_argument(
        "--out",
        metavar="NEW.json",
        help="the calibration to write (required; a resumed session remembers it)",
    )
    v.add_argument("--install", action="store_true", help="also put it where the daemon reads it")
    v.add_argument("--install-to", metavar="FILE", help="install here instead")
    v.add_argument("--config", metavar="FILE", help="idcmmd.toml naming the daemon's calibration")
    v.add_argument("--reload-pid", type=int, metavar="PID", help="SIGHUP this daemon after install")
    v.add_argument(
        "--readings", type=int, default=PIVOT.readings,
        help="articulations to take (%(default)s, ≥ 20)",
    )  # fmt: skip
    v.add_argument(
        "--min-spread",
        type=number("degrees", above=0.0),
        default=PIVOT.min_spread,
        metavar="DEG",
        help="refuse a swing narrower than this in either direction, degrees (%(default)s)",
    )
    v.add_argument(
        "--max-residual",
        type=positive_mm,
        default=PIVOT.max_residual,
        metavar="MM",
        help="refuse the result when a reading's tip is this far from the seat, mm (%(default)s)",
    )
    files = v.add_mutually_exclusive_group()
    files.add_argument("--session", metavar="FILE", help="new session file to record into")
    files.add_argument("--resume", metavar="FILE", help="continue this session where it stopped")
    v.add_argument("--seed", type=int, help="plan (and emulation) seed (0; resumed: the session's)")
    add_still_options(v)
    v.add_argument("--yes", action="store_true", help="answer every question with its default")
    v.set_defaults(run=run_pivot, max_distance_error=3.0, nominal=None, json=False)


def run(args: argparse.Namespace) -> int:
    """``idcmmd probe`` without a verb: say what is missing."""
    raise UsageError("name a verb: pivot (idcmmd probe pivot --help shows its options)")


def run_pivot(args: argparse.Namespace) -> int:
    require_arm(args, "(or --resume FILE to solve a complete session again)")
    from idcmm.daemon.bench.arms import arm_source
    from idcmm.daemon.bench.display import Display
    from idcmm.daemon.bench.options import (
        PivotOptions,
        bench_options,
        from_namespace,
        install_options,
    )
    from idcmm.daemon.bench.pivot_flow import PivotFlow

    opts = from_namespace(
        PivotOptions,
        args,
        bench=bench_options(args),
        install=install_options(args),
        out=args.out or "",
    )
    bench = opts.bench
    source = arm_source(bench.arm, bench.still, interactive=not args.yes) if bench.live else None
    return PivotFlow(opts, source, Display(sys.stdout, assume_yes=args.yes)).execute()
