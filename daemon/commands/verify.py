"""``idcmmd verify``: the arm's performance verification (length and articulation tests).

Argument handling only; the guided collection and the evaluation live in
:mod:`idcmm.daemon.bench.verification_flow`, imported when the command runs.
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING, Any

from idcmm.calibration.decision import DecisionRule
from idcmm.daemon.argtypes import positive_mm
from idcmm.daemon.bench.options import (
    VerifyOptions,
    add_arm_options,
    add_still_options,
    require_arm,
)

if TYPE_CHECKING:
    from idcmm.daemon.bench.arms import OperatorWrap
    from idcmm.daemon.bench.verification_flow import VerificationFlow
    from idcmm.daemon.commands import Subparsers

DESCRIPTION = """\
Verify the arm after ISO 10360-12 / ASME B89.4.22, guided step by step.

Two tests, each evaluated with the nominal and with the calibrated model from
the same readings, side by side:

  length test        the cuboid's certified length at locations spread over
                     heights and orientations, out to near the reach limit;
  articulation test  the stylus tip in a conical seat, the arm swung through
                     several articulations at several places (SPAT).

Every figure of a calibration that states its uncertainty comes with its
expanded uncertainty U (k = 2). Give maximum permissible errors (--mpe-length,
--mpe-spat) for a pass/fail, decided by --decision-rule (after ISO 14253-1):
guarded (the default) passes only when every figure plus its U is within the
MPE, fails when a figure less its U is out, and is otherwise indeterminate;
simple compares the figure alone. The report names the rule.
Every still pedal press is checked and saved before the next prompt, so an
interrupted run continues with --resume SESSION; --resume without an arm
evaluates a complete session again.

The calibration verified is the one given with --calibration, else the one
installed (the daemon's settings; with --emulate, where 'idcmmd calibrate
--emulate --install' puts it). An emulated arm with none installed is verified
with a demonstration calibration, and the report says so. An emulated run also
shows the true arm's figures on the same readings: what a perfect calibration
would reach.

Exit status: 0 done (and passed, when MPEs are given), 1 a test failed its
MPE (or was indeterminate, guarded), 2 bad input or no arm, 130 interrupted.
"""

#: The run's defaults, shown and used by the command line (one source).
DEFAULTS = VerifyOptions()


def register(subparsers: Subparsers) -> None:
    p = subparsers.add_parser(
        "verify",
        help="verify the arm: length and articulation tests, nominal vs calibrated",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arm_options(p, emulate_help="an emulated paper arm and its virtual operator")
    p.add_argument(
        "--calibration",
        metavar="CAL",
        help="the calibration to verify: a file, preset:NAME, or 'simulated' (a demonstration "
        "solved from a simulated paper session); default: the installed one",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="idcmmd.toml naming the installed calibration (/etc/idcmmd/idcmmd.toml)",
    )
    p.add_argument(
        "--nominal", metavar="CAL", help="the nominal model (default: the arm's EEPROM block)"
    )
    p.add_argument(
        "--test", choices=("length", "spat", "all"), default="all", help="which tests (all)"
    )
    p.add_argument(
        "--locations",
        type=int,
        default=DEFAULTS.locations,
        help="length-test locations (%(default)s)",
    )
    p.add_argument(
        "--places", type=int, default=DEFAULTS.places, help="articulation-test places (%(default)s)"
    )
    p.add_argument(
        "--articulations", type=int, default=DEFAULTS.articulations,
        help="articulations per place (%(default)s)",
    )  # fmt: skip
    files = p.add_mutually_exclusive_group()
    files.add_argument("--session", metavar="FILE", help="new session file to record into")
    files.add_argument(
        "--resume",
        metavar="FILE",
        help="continue this session where it stopped (without --port/--emulate: evaluate it)",
    )
    p.add_argument(
        "--hole-distance",
        type=positive_mm,
        metavar="MM",
        help="certified length D of the cuboid (40.05)",
    )
    p.add_argument("--mpe-length", type=positive_mm, metavar="MM", help="MPE of the length error")
    p.add_argument("--mpe-spat", type=positive_mm, metavar="MM", help="MPE of the SPAT deviation")
    p.add_argument(
        "--decision-rule",
        choices=[str(r) for r in DecisionRule],
        help="how a figure and its U decide against the MPE: guarded (PASS when |E| + U ≤ MPE, "
        "FAIL when |E| − U > MPE, else INDETERMINATE; the default) or simple (|E| ≤ MPE)",
    )
    p.add_argument("--seed", type=int, help="plan (and emulation) seed (0; resumed: the session's)")
    add_still_options(p)
    p.add_argument(
        "--max-distance-error",
        type=positive_mm,
        default=DEFAULTS.bench.max_distance_error,
        metavar="MM",
        help="reject a hole pair this far off D under the nominal model (%(default)s)",
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON (prompts: stderr)")
    p.add_argument("--plot", metavar="FILE", help="draw per-location errors (PNG, matplotlib)")
    p.add_argument("--yes", action="store_true", help="answer every question with its default")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    require_arm(args, "(or --resume FILE to evaluate a complete session)")
    from idcmm.daemon.bench.display import Display

    display = Display(sys.stderr if args.json else sys.stdout, assume_yes=args.yes)
    return verification_flow(args, display).execute()


def verification_flow(
    args: argparse.Namespace, display: Any, *, wrap: OperatorWrap | None = None
) -> VerificationFlow:
    """The verification of these arguments: options typed once, the arm (if any) chosen once.

    ``wrap`` goes around the emulated operator (tests make it err on purpose).
    """
    from idcmm.daemon.bench.arms import arm_source
    from idcmm.daemon.bench.options import VerifyOptions, bench_options, from_namespace
    from idcmm.daemon.bench.verification_flow import VerificationFlow

    opts = from_namespace(VerifyOptions, args, bench=bench_options(args))
    bench = opts.bench
    live = bench.live
    source = (
        arm_source(bench.arm, bench.still, interactive=not args.yes, wrap=wrap) if live else None
    )
    return VerificationFlow(opts, source, display, sys.stdout)
