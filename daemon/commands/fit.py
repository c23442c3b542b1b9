"""``idcmmd fit``: a plane, line, circle, sphere or cylinder through a point file.

Least squares of orthogonal distances; prints the shape, the form error
(max − min residual), the RMS, the number of points and the parameters'
standard uncertainties. A certified reference sphere measured this way
checks the arm; a part's features check the part.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING, Any

from idcmm.daemon.argtypes import millimetres
from idcmm.daemon.errors import Failure, UsageError

if TYPE_CHECKING:
    from idcmm.daemon.commands import Subparsers

KINDS = ("plane", "line", "circle", "sphere", "cylinder")
NAME = "idcmmd fit"


def register(subparsers: Subparsers) -> None:
    p = subparsers.add_parser(
        "fit",
        help="fit a plane, line, circle, sphere or cylinder to a point file",
        description="Fit a feature to the points of a file written by capture (or any CSV with "
        "x_mm,y_mm,z_mm columns, .xyz, .ply, .jsonl) by least orthogonal distances, and print "
        "its form error, RMS, number of points and uncertainties.",
    )
    p.add_argument("kind", choices=KINDS, help="the feature to fit")
    p.add_argument("points", metavar="POINTS", help="the point file")
    p.add_argument(
        "--ball-radius",
        type=millimetres,
        default=0.0,
        metavar="R",
        help="the points are centres of a ball of radius R mm: take it off the size (a sphere's, "
        "circle's or cylinder's diameter) or the position (a plane, towards the material)",
    )
    p.add_argument(
        "--inside",
        action="store_true",
        help="the feature was probed from inside (a bore, a socket): the ball adds to its size",
    )
    p.add_argument(
        "--calibration",
        metavar="CAL",
        help="the calibration the points were captured with: each quantity's standard "
        "uncertainty u and expanded U (k = 2), its part correlated across the points",
    )
    p.add_argument("--json", action="store_true", help="print one JSON document instead of text")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from idcmm.calibration.geometry import (
        FITS,
        SIZED_FITS,
        BallRadiusError,
        GeometryError,
        offset_plane,
        orient,
    )
    from idcmm.daemon.digitising.budget import fit_report
    from idcmm.daemon.digitising.budget import moved_mm as compensated_mm
    from idcmm.daemon.digitising.pointfiles import read_points

    points = read_points(args.points)
    moved = compensated_mm(points.comments)
    if args.ball_radius and moved:
        print(
            f"{NAME}: warning: {args.points}: its points were already moved {moved:g} mm from "
            f"the ball's centre (capture --ball-radius, its header's ball_radius_mm); "
            f"--ball-radius {args.ball_radius:g} compensates the ball a second time: leave it "
            "off, or capture the centres without --ball-radius",
            file=sys.stderr,
        )
    try:
        if args.kind in ("plane", "line"):
            fit = FITS[args.kind](points.xyz_mm)
        else:
            fit = SIZED_FITS[args.kind](points.xyz_mm, args.ball_radius, inside=args.inside)
        if args.kind == "plane" and points.axes is not None:
            fit = orient(fit, points.axes)  # the normal out of the material
        if args.kind == "plane" and args.ball_radius:
            if points.axes is None:
                raise UsageError(
                    f"{args.points}: --ball-radius on a plane needs the stylus directions "
                    "(ax,ay,az) to know which side the material is"
                )
            fit = offset_plane(fit, -args.ball_radius)
    except BallRadiusError as exc:  # an impossible --ball-radius: bad input
        raise UsageError(f"{args.points}: {exc}") from None
    except GeometryError as exc:  # points that do not determine the shape
        raise Failure(f"{args.points}: {exc}") from None
    doc = {"points": str(points.path), **fit.to_json()}
    if args.calibration:  # a refused calibration file (FileFormatError): exit 2 in cli.main
        doc["budget"] = fit_report(
            args.kind, fit, points, args.calibration, ball_radius_mm=args.ball_radius,
            inside=args.inside,
        )  # fmt: skip
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        print(format_fit(doc))
    return 0


def _value(v: Any) -> str:
    if isinstance(v, list):
        return "(" + ", ".join(_value(x) for x in v) + ")"
    if isinstance(v, float):
        return f"{v:.4f}"
    return "n/a" if v is None else str(v)


def format_fit(doc: dict[str, Any]) -> str:
    """The fit as aligned lines: parameters with their uncertainty, then the quality."""
    unc = doc["uncertainty"]
    lines = [f"{doc['kind']} through {doc['n']} points of {doc['points']}"]
    skip = {"kind", "points", "n", "uncertainty", "rms_mm", "form_mm", "budget"}
    skip |= {"residual_min_mm", "residual_max_mm"}
    for name, value in doc.items():
        if name in skip:
            continue
        text = _value(value)
        if name in unc:
            text += f"  ± {_value(unc[name])}"
        lines.append(f"  {name:18s} {text}")
    for name in ("offset_mm", "tilt_deg"):
        if name in unc and name not in doc:
            lines.append(f"  {'± ' + name:18s} {_value(unc[name])}")
    lines.append(f"  {'form_mm':18s} {doc['form_mm']:.4f}  (max − min residual)")
    lines.append(f"  {'rms_mm':18s} {doc['rms_mm']:.4f}")
    from idcmm.daemon.digitising.budget import NO_CALIBRATION, budget_lines

    lines += budget_lines(doc["budget"]) if "budget" in doc else [f"  {NO_CALIBRATION}"]
    return "\n".join(lines)
