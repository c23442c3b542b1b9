"""``idcmmd reprocess``: a capture's points re-made from its joint readings, with a calibration.

After a recalibration the old captures need not be measured again: their
points keep the joint readings they were made of (``j1_deg … j5_deg`` in
CSV, ``joint_deg`` in JSONL), and this command runs them through the given
calibration's kinematics, with each point's standard uncertainty from that
calibration's covariance (or the note why there is none). The output's
format follows its extension; a CSV has ``x_mm, y_mm, z_mm``,
``ux_mm, uy_mm, uz_mm``, the axis and the readings again.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from idcmm.daemon.argtypes import millimetres
from idcmm.daemon.errors import Failure, UsageError

if TYPE_CHECKING:
    from idcmm.daemon.commands import Subparsers

NAME = "idcmmd reprocess"


def register(subparsers: Subparsers) -> None:
    p = subparsers.add_parser(
        "reprocess",
        help="re-make a capture's points and uncertainties from its joint readings",
        description="Recompute the points of a capture (.csv or .jsonl written by capture, or "
        "any CSV with j1_deg..j5_deg columns) from their joint readings with another "
        "calibration, each with its standard uncertainty per axis (ux_mm, uy_mm, uz_mm) from "
        "the calibration's covariance.",
    )
    p.add_argument("input", metavar="IN", help="the capture (or CSV of joint readings) to read")
    p.add_argument(
        "--calibration", required=True, metavar="CAL", help="the calibration file to use"
    )
    p.add_argument(
        "--out", required=True, metavar="OUT", help="the file to write: .csv, .xyz, .ply, .jsonl"
    )
    p.add_argument("--frame", metavar="FRAME.json", help="write part coordinates of this frame")
    p.add_argument(
        "--ball-radius",
        type=millimetres,
        default=0.0,
        metavar="R",
        help="move each point R mm along the stylus, from the ball's centre to its contact",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace OUT if it exists (kept as OUT.bak)"
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from idcmm.calibration.fileio import atomic_write_text
    from idcmm.calibration.files import read_calibration
    from idcmm.daemon.digitising.framefile import read_frame
    from idcmm.daemon.digitising.pointfiles import format_of, points_text
    from idcmm.daemon.digitising.readings import read_readings, reprocess
    from idcmm.daemon.outputs import check_output, keep_backup

    out = Path(args.out)
    try:
        ext = format_of(out)
    except ValueError as exc:
        raise UsageError(f"--out {exc}") from None
    if Path(args.input).resolve() == out.resolve():
        raise UsageError(f"--out {out}: is the input; write the re-processed points elsewhere")
    check_output("--out", out, overwrite=args.overwrite)  # OutputError: exit 2
    model = read_calibration(args.calibration)  # a refused file: exit 2 in cli.main
    frame, frame_doc = read_frame(args.frame) if args.frame else (None, None)
    readings = read_readings(args.input)
    digest = model.digest()
    if frame_doc is not None and frame_doc.calibration not in (None, digest):
        print(f"{NAME}: warning: the frame was made with calibration {frame_doc.calibration}, "
              f"the points now with {digest}: define it again from re-processed points",
              file=sys.stderr)  # fmt: skip
    points = reprocess(readings, model, frame=frame, ball_radius_mm=args.ball_radius)
    comments = {
        "idcmm reprocess": f"{readings.path} with calibration {digest} ({args.calibration})",
        "coordinates": f"part frame {args.frame}" if args.frame else "base frame of the arm",
        "ball_radius_mm": (
            f"{args.ball_radius:g} (points moved from the ball's centre along the stylus)"
            if args.ball_radius
            else "0 (points are the tip as calibrated)"
        ),
        "axis": "unit stylus direction, handle towards tip",
        "u_mm": "standard uncertainty per axis (calibration, joints, averaging, ball)"
        if model.covariance is not None
        else points[0].u_note or "",
    }
    try:
        keep_backup(out)
        atomic_write_text(out, points_text(ext, comments, points))
    except OSError as exc:
        raise Failure(f"--out {out}: cannot write: {exc.strerror or exc}") from None
    print(f"{len(points)} points of {readings.path} re-made with calibration {digest} "
          f"into {out}")  # fmt: skip
    if model.covariance is None:
        print(f"{NAME}: {points[0].u_note}", file=sys.stderr)
    else:
        u = sorted(max(p.u_mm or (0.0,)) for p in points)
        print(f"largest standard uncertainty per point: median {u[len(u) // 2] * 1e3:.1f} µm, "
              f"max {u[-1] * 1e3:.1f} µm")  # fmt: skip
    return 0
