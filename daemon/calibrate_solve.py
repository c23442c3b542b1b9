"""``idcmmd calibrate solve``: solve a recorded session into a calibration file."""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Any

from idcmm.calibration.files import FileFormatError
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.session import read_session

log = logging.getLogger(__name__)


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "solve",
        help="solve a session of fixture insertions into a calibration file",
        description=__doc__,
    )
    p.add_argument("session", help="the idcmm-session/1 file to solve")
    p.add_argument("--nominal", required=True, help="calibration file to start from")
    p.add_argument("--out", required=True, help="calibration file to write")
    p.add_argument("--method", choices=("spsa", "lm", "spsa+lm"), default=None)
    p.add_argument(
        "--paper",
        action="store_true",
        help="SPSA exactly as the paper: all 29 free, 700 iterations",
    )
    p.add_argument(
        "--tuned-spsa",
        action="store_true",
        help="SPSA with scaling, gain calibration, averaging and blocking",
    )
    p.add_argument("--iterations", type=int, default=700, help="SPSA iterations K (700)")
    p.add_argument("--seed", type=int, default=0)
    group = p.add_mutually_exclusive_group()
    group.add_argument(
        "--holdout", type=int, default=0, metavar="K", help="keep K locations out of training"
    )
    group.add_argument("--validate", metavar="SESSION", help="validate on another session")
    p.add_argument("--fix", default="", metavar="NAME,...", help="hold more parameters at nominal")
    p.add_argument(
        "--free-d", action="store_true", help="estimate D too (reports the scale as unobservable)"
    )
    p.add_argument(
        "--hole-distance",
        type=float,
        default=None,
        metavar="MM",
        help="certified D (default: the session header's)",
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--plot", metavar="PNG", help="draw cost history and per-location errors")
    p.set_defaults(func=solve_command)


def solve_command(args: argparse.Namespace) -> int:
    from idcmm.calibration.report import format_table, plot, report_json
    from idcmm.calibration.solve import calibrate_session

    try:
        nominal = KinematicModel.load(args.nominal)
        session = read_session(args.session)
        validate = read_session(args.validate) if args.validate else None
    except FileFormatError as exc:
        print(f"idcmmd calibrate solve: {exc}", file=sys.stderr)
        return 2
    method = args.method or ("spsa" if args.paper else "spsa+lm")
    fix = [f.strip() for f in args.fix.split(",") if f.strip()]
    try:
        cal = calibrate_session(
            session,
            nominal,
            method=method,
            paper=args.paper,
            tuned=args.tuned_spsa,
            iterations=args.iterations,
            seed=args.seed,
            holdout=args.holdout,
            validate=validate,
            fix=fix,
            free_hole_distance=args.free_d,
            hole_distance_mm=args.hole_distance,
        )
    except ValueError as exc:
        print(f"idcmmd calibrate solve: {exc}", file=sys.stderr)
        return 2
    cal.model.save(args.out)
    print(report_json(cal) if args.json else format_table(cal))
    if args.plot:
        try:
            plot(cal, args.plot)
        except ImportError:
            print(
                "idcmmd calibrate solve: --plot needs matplotlib (pip install idcmm[plot])",
                file=sys.stderr,
            )
            return 1
    for w in cal.warnings:
        log.warning("%s", w)
    return 0 if cal.result.success else 1
