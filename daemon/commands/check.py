"""``idcmmd check``: the two-minute interim check against the installed calibration."""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING, Any

from idcmm.daemon.argtypes import positive_mm
from idcmm.daemon.bench.options import add_arm_options, add_still_options, require_arm

if TYPE_CHECKING:
    from idcmm.daemon.bench.arms import OperatorWrap
    from idcmm.daemon.bench.check_flow import CheckFlow
    from idcmm.daemon.commands import Subparsers

DESCRIPTION = """\
A two-minute interim check of the arm against its calibration, guided step by step.

Two hole pairs of the cuboid and one cone-seat place with twelve articulations
(2 min 24 s at the bench), always in the same places: leave the cuboid and the
seat where the first check put them. The readings are compared with what the
calibration predicts, within its stated uncertainty: each pair's length
against the certified distance, each articulation against the seat's mean,
and every position against the reference: the first consistent check of
this calibration (or the one taken with --new-reference): a joint whose zero
moved shows there.

The verdict (consistent or drifted, the figure furthest out with its U and
what to do) is appended to the history, checks.jsonl beside the calibration
file checked (--history FILE elsewhere); the daemon's status and
'idcmmd watch' show the latest and say "recalibrate" when it failed (or when
none passed within the daemon's check_period_days).

Exit status: 0 consistent, 1 drifted (or a failure after the collection),
2 bad input or no arm, 130 interrupted.
"""


def register(subparsers: Subparsers) -> None:
    p = subparsers.add_parser(
        "check",
        help="interim check: a few readings against the installed calibration",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arm_options(p, emulate_help="an emulated paper arm and its virtual operator")
    p.add_argument(
        "--calibration",
        metavar="CAL",
        help="the calibration file to check, one that states its covariance as idcmmd "
        "calibrate writes it (default: the installed one)",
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
        "--history",
        metavar="FILE",
        help="the history to append the verdict to (default: checks.jsonl beside the "
        "calibration); the positions' reference is kept beside it, check-reference.json",
    )
    p.add_argument(
        "--new-reference",
        action="store_true",
        help="take this check as the positions' reference (after moving the seat or cuboid)",
    )
    files = p.add_mutually_exclusive_group()
    files.add_argument("--session", metavar="FILE", help="new session file to record into")
    files.add_argument(
        "--resume",
        metavar="FILE",
        help="continue this check where it stopped (without --port/--emulate: evaluate a "
        "complete one again; the history gets no second line)",
    )
    p.add_argument(
        "--hole-distance",
        type=positive_mm,
        metavar="MM",
        help="the cuboid's certified hole distance D (the paper's 40.05)",
    )
    p.add_argument(
        "--seed", type=int, help="the emulated operator's seed (0); the places never change"
    )
    add_still_options(p)
    p.add_argument(
        "--max-distance-error",
        type=positive_mm,
        default=3.0,
        metavar="MM",
        help="reject a hole pair this far off D under the nominal model (3)",
    )
    p.add_argument("--json", action="store_true", help="print the record as JSON (prompts: stderr)")
    p.add_argument("--yes", action="store_true", help="answer every question with its default")
    p.set_defaults(run=run, plot=None, mpe_length=None, mpe_spat=None, decision_rule=None)


def run(args: argparse.Namespace) -> int:
    require_arm(args, "(or --resume FILE to evaluate a complete check)")
    from idcmm.daemon.bench.display import Display

    display = Display(sys.stderr if args.json else sys.stdout, assume_yes=args.yes)
    return check_flow(args, display).execute()


def check_flow(
    args: argparse.Namespace, display: Any, *, wrap: OperatorWrap | None = None
) -> CheckFlow:
    """The check of these arguments: options typed once, the arm (if any) chosen once."""
    from idcmm.daemon.bench.arms import arm_source
    from idcmm.daemon.bench.check_flow import CheckFlow, CheckOptions
    from idcmm.daemon.bench.options import VerifyOptions, bench_options, from_namespace

    bench = bench_options(args)
    opts = CheckOptions(
        verify=from_namespace(VerifyOptions, args, bench=bench),
        history=args.history,
        new_reference=bool(args.new_reference),
    )
    source = (
        arm_source(bench.arm, bench.still, interactive=not args.yes, wrap=wrap)
        if bench.live
        else None
    )
    return CheckFlow(opts, source, display, sys.stdout)
