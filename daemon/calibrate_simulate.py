"""``idcmmd calibrate simulate``: write a simulated calibration experiment to a folder.

Simulates the paper's experiment (Table 2 as the true arm, Table 1 as the
nominal model, the two-hole cuboid on a horizontal plate) and writes
``nominal.json``, ``truth.json``, ``train.jsonl`` and ``validate.jsonl``; then
prints the mean hole-distance error |D − |p⁰ − p¹|| of the nominal and of the
true model on the validation locations, the figure a calibration must reach.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from idcmm.calibration.files import FileFormatError
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.session import read_session
from idcmm.calibration.simulate import PRESET_FILES, hole_distance_errors, simulate_preset


def _heights(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated plate heights in mm such as 30,80, got {text!r}"
        ) from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one plate height, e.g. 30")
    return values


def _count(minimum: int) -> Any:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value}")
        return value

    return parse


def _noise(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected degrees, got {text!r}") from None
    if not 0.0 <= value < 10.0:
        raise argparse.ArgumentTypeError(f"expected a noise in [0, 10) degrees, got {value}")
    return value


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "simulate",
        help="simulate the paper's fixture experiment into a folder",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--preset", choices=("paper",), default="paper", help="experiment to simulate"
    )
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="folder to write")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument(
        "--locations", type=_count(1), default=45, help="training locations (default 45)"
    )
    parser.add_argument(
        "--validation", type=_count(0), default=15, help="validation locations (default 15)"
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
        type=_heights,
        default=None,
        metavar="H[,H...]",
        help="plate heights in mm above the base, used in turn (default 30)",
    )
    parser.add_argument(
        "--wrist-flip",
        choices=("none", "alternate"),
        default="none",
        help="wrist posture: always the same, or turned over at every other location",
    )
    parser.add_argument("--force", action="store_true", help="replace files already in DIR")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out: Path = args.out
    if out.exists() and not out.is_dir():
        print(f"idcmmd calibrate simulate: {out} exists and is not a folder", file=sys.stderr)
        return 2
    if out.is_dir() and any(out.iterdir()) and not args.force:
        print(
            f"idcmmd calibrate simulate: {out} already holds files; "
            "choose an empty folder or pass --force to replace the simulation files",
            file=sys.stderr,
        )
        return 2
    try:
        paths = simulate_preset(
            out,
            preset=args.preset,
            seed=args.seed,
            locations=args.locations,
            validation=args.validation,
            noise_deg=args.noise_deg,
            heights_mm=args.heights,
            wrist_flip="alternate" if args.wrist_flip == "alternate" else False,
            overwrite=args.force,
        )
    except (ValueError, OSError) as exc:
        print(f"idcmmd calibrate simulate: {exc}", file=sys.stderr)
        return 1
    for role in PRESET_FILES:
        print(f"wrote {paths[role]}  ({role})")
    if args.validation == 0:
        return 0
    try:
        session = read_session(paths["validate"])
        q0, q1, _ = session.pairs()
        d = session.hole_distance_mm
        for role in ("nominal", "truth"):
            err = hole_distance_errors(KinematicModel.load(paths[role]), q0, q1, d)
            print(
                f"validation |D - |p0 - p1||, {role:7s} model: mean {err.mean():.4f} mm, "
                f"std {err.std():.4f} mm, max {err.max():.4f} mm ({err.size} locations)"
            )
    except FileFormatError as exc:
        print(
            f"idcmmd calibrate simulate: cannot read back what was written: {exc}", file=sys.stderr
        )
        return 1
    return 0
