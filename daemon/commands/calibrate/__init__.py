"""``idcmmd calibrate``: the guided calibration at the bench, and its offline verbs.

``idcmmd calibrate [--port URL | --emulate] ...`` runs the technician's guided
flow (:mod:`idcmm.daemon.bench.calibration_flow`); ``calibrate simulate`` writes a
simulated experiment and ``calibrate solve`` solves a recorded session. Only
argument handling lives here; the solvers are imported when a verb runs.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import TYPE_CHECKING, Any

from idcmm.calibration.files import read_calibration, write_calibration
from idcmm.daemon.argtypes import integer, number, positive_mm
from idcmm.daemon.bench.options import CalibrateOptions, add_arm_options, add_still_options
from idcmm.daemon.commands.calibrate.simulate import register_simulate
from idcmm.daemon.errors import Failure, UsageError
from idcmm.daemon.outputs import check_output, check_plot, keep_backup

if TYPE_CHECKING:
    from idcmm.calibration.solver.fit import Method
    from idcmm.daemon.bench.arms import OperatorWrap
    from idcmm.daemon.bench.calibration_flow import CalibrationFlow
    from idcmm.daemon.commands import Subparsers

log = logging.getLogger(__name__)

DESCRIPTION = """\
Calibrate the arm with the two-hole fixture, guided step by step.

Connect the arm (--port) or use an emulated one (--emulate). The prompts say
where to put the fixture, which wrist posture to use and which hole to touch;
every still pedal press is checked and saved before the next prompt, so an
interrupted run continues with --resume SESSION. At the end the session is
solved, the report printed and the calibration written (--install puts it
where the daemon reads it).

Offline steps: 'calibrate simulate' writes a simulated experiment,
'calibrate solve' solves a recorded session.
"""

SOLVE_DESCRIPTION = """\
Solve a recorded session into a calibration file. The hole pairs and the
cone-seat articulations are weighted by one physical noise model: each joint's
resolution (from the arm's counts per revolution in the session header), its
repeatability (from the repeat records; without them, estimated after the
mistakes are out) and the seating of the ball. Gross errors (a wrong hole, a
ball not seated) are found with a robust scale, left out and named with the
command that re-measures them. The default runs SPSA, then least squares.
Exit 0: converged and accepted (consistent with the noise model, better than
the nominal on the held-out data), the calibration written to --out. Exit 1:
not converged, a design that cannot identify its parameters, or a calibration
refused (the report says why); nothing written. Exit 2: a bad file or option.
"""


USAGE = """\
idcmmd calibrate (--port URL | --emulate | --resume SESSION) [options]
       idcmmd calibrate simulate --out DIR [options]
       idcmmd calibrate solve SESSION --nominal CAL --out CAL [options]"""

#: The guided run's defaults, shown and used by the command line (one source).
GUIDED = CalibrateOptions()


class _Steps(argparse._SubParsersAction):
    """The offline steps; an option of the guided calibration given before one is refused
    (it would be ignored: ``calibrate --install solve …`` installs nothing).

    ``guided`` maps the guided options' destinations to their flag and default (set by
    ``register`` once the options are there).
    """

    guided: dict[str, tuple[str, Any]]

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.guided = {}

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        step = values[0] if values else "?"
        for dest, (flag, default) in self.guided.items():
            if getattr(namespace, dest, default) != default:
                parser.error(f"{flag} belongs to the guided calibration, not to 'calibrate {step}'")
        super().__call__(parser, namespace, values, option_string)


def register(subparsers: Subparsers) -> None:
    parser = subparsers.add_parser(
        "calibrate",
        help="calibrate the arm with the two-hole fixture (guided), or simulate / solve",
        description=DESCRIPTION,
        usage=USAGE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_guided_options(parser)
    guided = {
        a.dest: (a.option_strings[-1], a.default)
        for a in parser._actions
        if a.option_strings and a.dest != "help"
    }
    parser.set_defaults(run=run)
    verbs = parser.add_subparsers(
        dest="calibrate_command",
        metavar="STEP",
        prog="idcmmd calibrate",  # not the custom usage: each step's own starts with its name
        action=_Steps,
        title="offline steps",
    )
    assert isinstance(verbs, _Steps)
    verbs.guided = guided
    register_simulate(verbs)
    _register_solve(verbs)


# --------------------------------------------------------------------- guided
def _add_guided_options(parser: argparse.ArgumentParser) -> None:
    src = parser.add_argument_group("arm")
    add_arm_options(
        src, emulate_help="an emulated paper arm whose virtual operator follows the prompts"
    )
    src.add_argument("--nominal", metavar="CAL", help="start from this calibration file")
    flow = parser.add_argument_group("collection")
    counts = {"locations": "training locations", "validation": "held-out locations",
              "repeats": "repeated pairs for the noise"}  # fmt: skip
    for name, what in counts.items():  # None: not given (the bench-time budget may trim it)
        flow.add_argument(f"--{name}", type=int, metavar="N",
                          help=f"{what} ({getattr(GUIDED, name)})")  # fmt: skip
    flow.add_argument(
        "--bench-minutes",
        type=number("minutes", above=0.0),
        default=GUIDED.bench_minutes,
        metavar="M",
        help="the bench time the plan must fit by the time model (%(default)g): a design "
        "over it loses, in turn, held-out cone-seat places, validation locations, repeat "
        "pairs, training places and locations not given on the command line, never below "
        "what the solve needs (docs/calibration.md, Bench time)",
    )
    files = flow.add_mutually_exclusive_group()
    files.add_argument("--session", metavar="FILE", help="new session file to record into")
    files.add_argument("--resume", metavar="FILE", help="continue this session where it stopped")
    flow.add_argument(
        "--remeasure",
        metavar="LOC,...",
        help="with --resume: measure these locations again (e.g. an outlier of the report)",
    )
    flow.add_argument(
        "--remeasure-articulation",
        metavar="PLACE:ART,...",
        help="with --resume: take these cone-seat articulations again (e.g. 2:5, an outlier "
        "of the report)",
    )
    flow.add_argument(
        "--seed", type=int, help="placement plan (and emulation) seed (0; resumed: the session's)"
    )
    flow.add_argument(
        "--hole-distance", type=positive_mm, metavar="MM", help="certified D of the fixture (40.05)"
    )
    flow.add_argument("--bounds", metavar="LO,HI", help="D's tolerance band in mm (39.80,40.20)")
    flow.add_argument("--fixture", metavar="NAME", help="the fixture's name or serial number")
    flow.add_argument(
        "--heights",
        default=GUIDED.heights,
        metavar="MM,MM",
        help="plate height and spacer-block top above the base, mm (%(default)s)",
    )
    flow.add_argument(
        "--max-distance-error",
        type=positive_mm,
        default=GUIDED.bench.max_distance_error,
        metavar="MM",
        help="reject an insertion whose hole distance is this far off D under the nominal "
        "(%(default)s)",
    )
    add_still_options(flow)
    _add_cone_options(parser)
    _add_stop_options(parser)
    out = parser.add_argument_group("result")
    out.add_argument("--out", metavar="CAL", help="calibration file to write (beside the session)")
    out.add_argument("--no-solve", action="store_true", help="stop after collecting")
    out.add_argument("--install", action="store_true", help="install where the daemon reads it")
    out.add_argument("--install-to", metavar="PATH", help="the daemon's calibration file")
    out.add_argument("--config", metavar="FILE", help="idcmmd.toml naming the daemon's calibration")
    out.add_argument(
        "--reload-pid", type=int, metavar="PID", help="SIGHUP this daemon after install"
    )
    out.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument("--yes", action="store_true", help="answer every question with its default")


def _add_cone_options(parser: argparse.ArgumentParser) -> None:
    cone = parser.add_argument_group("cone seat (after the hole pairs)")
    cone.add_argument(
        "--cone-places",
        type=int,
        metavar="N",
        help=f"places of the conical seat, on both heights ({GUIDED.cone_places})",
    )
    cone.add_argument(
        "--cone-held-out",
        type=int,
        metavar="N",
        help="more places kept out of the solve, to show the articulation spread before and "
        f"after on places it never saw ({GUIDED.cone_held_out})",
    )
    cone.add_argument(
        "--articulations",
        type=int,
        metavar="N",
        help="articulations at each place: stylus tilted up to 30° in several directions, "
        f"both wrist postures ({GUIDED.articulations})",
    )
    cone.add_argument(
        "--no-articulation",
        action="store_true",
        help="skip the cone seat (a bench without one): a holes-only calibration, "
        "which leaves the tip offset along the stylus unseen",
    )


def _add_stop_options(parser: argparse.ArgumentParser) -> None:
    stop = parser.add_argument_group("stopping early (docs/calibration.md, Bench time)")
    stop.add_argument(
        "--target-hole-mm",
        type=float,
        metavar="MM",
        help="skip the training locations left once the predicted held-out hole error (RMS) "
        "is this small (none: every location)",
    )
    stop.add_argument(
        "--target-articulation-mm",
        type=float,
        metavar="MM",
        help="skip the cone-seat places left once the predicted articulation spread (RMS) is "
        "this small (none: every place)",
    )


def run(args: argparse.Namespace, *, wrap: OperatorWrap | None = None) -> int:
    """The guided flow; without an arm (and no step) say what is missing.

    ``wrap`` goes around the emulated operator (tests make it err on purpose).
    """
    if getattr(args, "calibrate_command", None) is None and not (
        args.port or args.emulate or args.resume
    ):
        raise UsageError(
            "no arm: pass --port URL (e.g. /dev/microscribe) or --emulate for the guided "
            "calibration, --resume SESSION to continue one, or a step: simulate, solve "
            "(idcmmd calibrate --help shows every option)"
        )
    from idcmm.daemon.bench.display import Display

    display = Display(sys.stderr if args.json else sys.stdout, assume_yes=args.yes)
    return guided_flow(args, display, wrap=wrap).execute()


def guided_flow(
    args: argparse.Namespace, display: Any, *, wrap: OperatorWrap | None = None
) -> CalibrationFlow:
    """The guided calibration of these arguments: options typed once, the arm chosen once."""
    from idcmm.daemon.bench.arms import arm_source
    from idcmm.daemon.bench.budget import DESIGN_FLAGS
    from idcmm.daemon.bench.calibration_flow import CalibrationFlow
    from idcmm.daemon.bench.options import (
        CalibrateOptions,
        bench_options,
        from_namespace,
        install_options,
    )

    # the design counts are None unless given: the budget trims only the others
    explicit = frozenset(k for k in DESIGN_FLAGS if getattr(args, k, None) is not None)
    counts = {k: getattr(GUIDED, k) for k in DESIGN_FLAGS if k not in explicit}
    opts = from_namespace(
        CalibrateOptions,
        args,
        bench=bench_options(args),
        install=install_options(args),
        explicit=explicit,
        **counts,
    )
    source = arm_source(opts.bench.arm, opts.bench.still, interactive=not args.yes, wrap=wrap)
    return CalibrationFlow(opts, source, display)


# ---------------------------------------------------------------------- solve
def _register_solve(verbs: Subparsers) -> None:
    p = verbs.add_parser(
        "solve",
        help="solve a session of fixture insertions into a calibration file",
        description=SOLVE_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("session", help="the session file (idcmm-session/1) to solve")
    p.add_argument("--nominal", required=True, metavar="CAL", help="calibration file to start from")
    p.add_argument("--out", required=True, metavar="CAL", help="calibration file to write")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace CAL (and the --plot) if it exists (the old one is kept as CAL.bak)",
    )
    p.add_argument(
        "--method",
        choices=("spsa", "lm", "spsa+lm"),
        default=None,
        help="solver: SPSA (in whitened coordinates), Levenberg-Marquardt least squares, or "
        "SPSA then least squares (default spsa+lm)",
    )
    p.add_argument(
        "--paper",
        action="store_true",
        help="SPSA exactly as the paper: the paper's gains, all 29 free, 700 iterations (alone)",
    )
    p.add_argument(
        "--tuned-spsa",
        action="store_true",
        help="SPSA on Eq. 13 over each term's noise, with per-unknown scaling, gain "
        "calibration and blocking (alone)",
    )
    p.add_argument(
        "--iterations", type=integer(minimum=1), default=700, help="SPSA iterations K (700)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of SPSA's perturbations (0)")
    group = p.add_mutually_exclusive_group()
    group.add_argument(
        "--holdout",
        type=integer(minimum=0),
        default=0,
        metavar="K",
        help="keep K locations out of training",
    )
    group.add_argument(
        "--validate",
        metavar="SESSION",
        help="validate on another session (its hole pairs and cone-seat places)",
    )
    p.add_argument("--fix", default="", metavar="NAME,...", help="hold more parameters at nominal")
    p.add_argument(
        "--free-d", action="store_true", help="estimate D too (reports the scale as unobservable)"
    )
    p.add_argument(
        "--hole-distance",
        type=positive_mm,
        default=None,
        metavar="MM",
        help="certified D (default: the session header's)",
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument(
        "--plot",
        metavar="PNG",
        help="draw the cost history, the per-location errors and the articulation spread",
    )
    p.set_defaults(run=run_solve)


def solve_method(args: argparse.Namespace) -> Method:
    """The one strategy the flags name (``--paper`` and ``--tuned-spsa`` run SPSA alone)."""
    from idcmm.calibration.solver.fit import Method

    if args.paper and args.tuned_spsa:
        raise ValueError("--paper and --tuned-spsa are two different SPSA runs; choose one")
    if args.paper or args.tuned_spsa:
        flag = "--paper" if args.paper else "--tuned-spsa"
        if args.method not in (None, "spsa"):
            raise ValueError(
                f"{flag} runs SPSA alone; it does not combine with --method {args.method}"
            )
        return Method.PAPER if args.paper else Method.TUNED
    return Method.parse(args.method or "spsa+lm")


def run_solve(args: argparse.Namespace) -> int:
    from idcmm.calibration.session import read_session
    from idcmm.calibration.solver.calibrate import DesignRefused, calibrate_session
    from idcmm.calibration.solver.fit import FitOptions
    from idcmm.calibration.solver.report import format_table, plot, report_json

    # before solving: a result that cannot be written is refused now, not after
    check_output("--out", args.out, overwrite=args.overwrite)
    if args.plot:
        check_plot("--plot", args.plot, overwrite=args.overwrite)
    nominal = read_calibration(args.nominal)
    session = read_session(args.session)
    validate = read_session(args.validate) if args.validate else None
    fix = tuple(f.strip() for f in args.fix.split(",") if f.strip())
    try:
        options = FitOptions(
            method=solve_method(args),
            iterations=args.iterations,
            fix=fix,
            free_hole_distance=args.free_d,
        )
        cal = calibrate_session(
            session,
            nominal,
            options,
            seed=args.seed,
            holdout=args.holdout,
            validate=validate,
            hole_distance_mm=args.hole_distance,
        )
    except DesignRefused as exc:
        raise Failure(f"{exc}; {args.out} not written") from None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    refused = cal.refusal()
    if refused is None:  # the results on disk first: a closed stdout costs nothing
        try:
            if args.plot:
                keep_backup(args.plot)
                plot(cal, args.plot)
            keep_backup(args.out)
            write_calibration(cal.model, args.out)
        except OSError as exc:  # checked before solving; the disk can still fill meanwhile
            raise Failure(f"cannot write: {exc.strerror or exc}") from None
    print(report_json(cal) if args.json else format_table(cal))  # the table lists the warnings
    if args.json:  # said once for a person too, where the JSON is not read
        for w in cal.warnings:
            log.warning("%s", w)
    if refused is not None:  # no calibration at --out that a script could take for one
        raise Failure(f"{refused}; {args.out} not written")
    return 0
