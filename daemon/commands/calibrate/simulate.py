"""``idcmmd calibrate simulate``: a simulated calibration experiment written to a folder.

The offline step that makes sessions whose true arm is known (for trying
``calibrate solve`` and for the figures a calibration must reach); its
argument handling lives here, beside the guided command (the package's
``__init__``), and the simulation is imported when it runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from idcmm.calibration.fileio import FileFormatError
from idcmm.calibration.files import read_calibration
from idcmm.daemon.argtypes import integer, numbers
from idcmm.daemon.errors import Failure, UsageError
from idcmm.daemon.outputs import check_output_folder, keep_backup

if TYPE_CHECKING:
    from idcmm.calibration.session import Session
    from idcmm.daemon.commands import Subparsers

SIMULATE_DESCRIPTION = """\
Simulate a calibration experiment into a folder: the paper's true arm
(Table 2) takes the readings, its nominal model (Table 1) is the starting
point. The default design is the guided calibration's: the two-hole cuboid on
the plate and on the spacer block (30 and 80 mm), the wrist turned over at
every other location, and 4 cone-seat places of 8 articulations each (the
stylus tilted up to 30 degrees in several directions, both wrist postures);
3 more cone-seat places at other heights are held out for validation.
--design paper gives the paper's experiment: one plate, one wrist posture, no
cone seat. Writes nominal.json, truth.json, train.jsonl and validate.jsonl,
then prints the validation figures of the nominal and of the true model: the
figures a calibration must reach.
"""


def _noise(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected degrees, got {text!r}") from None
    if not 0.0 <= value < 10.0:
        raise argparse.ArgumentTypeError(f"expected a noise in [0, 10) degrees, got {value}")
    return value


def _wrist_flip(choice: str) -> Literal["alternate"] | bool:
    return "alternate" if choice == "alternate" else False


def register_simulate(verbs: Subparsers) -> None:
    parser = verbs.add_parser(
        "simulate",
        help="simulate a calibration experiment (the guided design or the paper's) into a folder",
        description=SIMULATE_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--preset", choices=("paper",), default="paper", help="experiment to simulate"
    )
    parser.add_argument(
        "--design",
        choices=("guided", "paper"),
        default="guided",
        help="placements: the guided calibration's (two heights, wrist turned over, cone-seat "
        "articulations; the default) or the paper's (one plate, one wrist posture)",
    )
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="folder to write")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument(
        "--locations", type=integer(minimum=1), default=45, help="training locations (default 45)"
    )
    parser.add_argument(
        "--validation",
        type=integer(minimum=0),
        default=15,
        help="validation locations (default 15)",
    )
    parser.add_argument(
        "--noise-deg",
        type=_noise,
        default=None,
        metavar="S",
        help="per-insertion joint-reading noise in degrees (default: the preset's, 0.004)",
    )
    parser.add_argument(
        "--heights",
        type=numbers("mm", minimum=0.0),
        default=None,
        metavar="H[,H...]",
        help="plate heights in mm above the base, used in turn (default: the design's, "
        "30,80 guided, 30 paper)",
    )
    parser.add_argument(
        "--wrist-flip",
        choices=("none", "alternate"),
        default=None,
        help="wrist posture: always the same, or turned over at every other location "
        "(default: the design's, alternate guided, none paper)",
    )
    parser.add_argument(
        "--places",
        type=integer(minimum=0),
        default=None,
        help="cone-seat places for training, 8 articulations each (default: 4 guided, 0 paper)",
    )
    parser.add_argument(
        "--held-out-places",
        type=integer(minimum=0),
        default=None,
        help="cone-seat places kept for validation (default: 3 guided, 0 paper)",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the simulation files already in DIR (the old ones are kept as NAME.bak)",
    )
    parser.add_argument("--force", action="store_true", help="the same as --overwrite")
    parser.set_defaults(run=run_simulate)


def run_simulate(args: argparse.Namespace) -> int:
    from idcmm.calibration.session import read_session
    from idcmm.calibration.simulation.experiment import PRESET_FILES, simulate_preset

    out: Path = args.out
    overwrite = args.overwrite or args.force
    check_output_folder("--out", out)  # before simulating: a folder that cannot be made
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise UsageError(
            f"--out {out} already holds files; choose an empty folder or pass --overwrite to "
            "replace the simulation files (the old ones are kept as NAME.bak)"
        )
    if overwrite:
        for name in PRESET_FILES.values():
            keep_backup(out / name)
    try:
        paths = simulate_preset(
            out,
            preset=args.preset,
            design=args.design,
            seed=args.seed,
            locations=args.locations,
            validation=args.validation,
            noise_deg=args.noise_deg,
            heights_mm=args.heights,
            wrist_flip=None if args.wrist_flip is None else _wrist_flip(args.wrist_flip),
            places=args.places,
            held_out_places=args.held_out_places,
            overwrite=overwrite,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        where = f" ({exc.filename})" if exc.filename else ""
        raise Failure(f"cannot write the simulation: {exc.strerror or exc}{where}") from None
    for role in PRESET_FILES:
        print(f"wrote {paths[role]}  ({role})")
    try:
        _print_validation(read_session(paths["validate"]), paths)
    except FileFormatError as exc:
        raise Failure(f"cannot read back what was written: {exc}") from None
    return 0


def _print_validation(session: Session, paths: dict[str, Path]) -> None:
    """The validation figures of the nominal and the true model: what a calibration must reach."""
    from idcmm.calibration.simulation.virtual_arm import hole_distance_errors
    from idcmm.calibration.verify import spat_test

    q0, q1, _ = session.pairs()
    d = session.hole_distance_mm
    places = {p: q for p, (_, q) in session.spat_readings().items()}
    for role in ("nominal", "truth"):
        model = read_calibration(paths[role])
        if q0.shape[0]:
            err = hole_distance_errors(model, q0, q1, d)
            print(
                f"validation |D - |p0 - p1||, {role:7s} model: mean {err.mean():.4f} mm, "
                f"std {err.std():.4f} mm, max {err.max():.4f} mm ({err.size} locations)"
            )
        if places:
            spat = spat_test(model, places)
            print(
                f"validation articulation, {role:7s} model: largest deviation "
                f"{spat.max_mm:.4f} mm, 2 sigma {spat.two_sigma_mm:.4f} mm "
                f"({len(places)} cone-seat places)"
            )
