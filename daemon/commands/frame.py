"""``idcmmd frame define``: a part coordinate system from digitised points.

3-2-1 (the default): a plane (≥ 3 points), a line on a second face (≥ 2
points), an origin point on a third; or ``--method 3-point``: an origin, a
point on +X, a point in the XY plane on the +Y side. Each is a point file as
``capture`` writes it, or ``-`` to take it live with the pedal. The frame
file (``idcmm-frame/1``) is written atomically; ``capture --frame`` and
``watch --frame`` then report part coordinates.
"""

from __future__ import annotations

import argparse
import re
from typing import TYPE_CHECKING, Any

from idcmm.daemon.argtypes import millimetres
from idcmm.daemon.config import add_zenoh_arguments
from idcmm.daemon.errors import Failure, UsageError
from idcmm.daemon.outputs import check_output, keep_backup

if TYPE_CHECKING:
    from idcmm.daemon.commands import Subparsers

NAME = "idcmmd frame define"
#: The fewest points of each live feature, and the most (the origin is one point).
LIVE = {
    "plane": (3, None, "points on the primary face (the plane)"),
    "line": (2, None, "points along the secondary face, in the direction of +X"),
    "origin": (1, 1, "point on the third face (the origin's X)"),
    "x": (1, 1, "point on the +X axis"),
    "xy": (1, 1, "point in the XY plane on the +Y side"),
}


def register(subparsers: Subparsers) -> None:
    p = subparsers.add_parser(
        "frame",
        help="define a part coordinate system from digitised points",
        description="Part coordinate systems (frame files) for capture and watch.",
    )
    p.set_defaults(run=run)
    verbs = p.add_subparsers(dest="verb", metavar="VERB")
    d = verbs.add_parser(
        "define",
        help="make a frame file from a plane, a line and an origin (or three points)",
        description="Make a frame file. 3-2-1: Z is the plane's normal, out of the material "
        "(against the stylus); X runs along the line's points projected on the plane, first "
        "to last; Y = Z × X; the origin is where the plane, the plane through the line "
        "perpendicular to it and the plane through the origin point perpendicular to X meet. "
        "3-point: origin O, X towards the X point, the XY point on the +Y side. Each input is "
        "a point file, or - to take the points live with the pedal (right pedal takes a point, "
        "left pedal ends a feature).",
    )
    d.add_argument(
        "--method", choices=("3-2-1", "3-point"), default="3-2-1", help="how (default 3-2-1)"
    )
    d.add_argument("--plane", metavar="P", help="3-2-1: the plane's points (file or -)")
    d.add_argument("--line", metavar="L", help="3-2-1: the line's points (file or -)")
    d.add_argument("--origin", metavar="O", help="the origin point(s) (file or -)")
    d.add_argument("--x", metavar="X", help="3-point: a point on +X (file or -)")
    d.add_argument("--xy", metavar="XY", help="3-point: a point in the XY plane, +Y side")
    d.add_argument("--out", required=True, metavar="FRAME.json", help="the frame file to write")
    d.add_argument(
        "--overwrite",
        action="store_true",
        help="replace FRAME.json if it exists (the old one is kept as FRAME.json.bak)",
    )
    d.add_argument(
        "--calibration",
        metavar="CAL",
        help="the calibration the point files were captured with: the origin's and the axes' "
        "standard uncertainty u and expanded U (k = 2)",
    )
    d.add_argument("--arm", default="arm0", metavar="NAME", help="the arm, for live points")
    d.add_argument(
        "--ball-radius",
        type=millimetres,
        default=0.0,
        metavar="R",
        help="for live points: move each R mm along the stylus (ball centre to contact)",
    )
    add_zenoh_arguments(d)
    d.set_defaults(run=run_define)


def run(args: argparse.Namespace) -> int:
    """``idcmmd frame`` without a verb: say what is missing."""
    raise UsageError("name a verb: define (idcmmd frame define --help shows its options)")


def _calibration_of(comments: dict[str, str]) -> str | None:
    m = re.search(r"calibration (\S+)", comments.get("idcmm capture", ""))
    return m.group(1) if m and m.group(1) != "None" else None


def run_define(args: argparse.Namespace) -> int:
    from idcmm.calibration.geometry import GeometryError, frame_3point, frame_321
    from idcmm.daemon.digitising.framefile import frame_document, write_frame
    from idcmm.daemon.digitising.pointfiles import read_points

    names = ("plane", "line", "origin") if args.method == "3-2-1" else ("origin", "x", "xy")
    other = {"plane", "line", "x", "xy"} - set(names)
    given = [n for n in other if getattr(args, n) is not None]
    if given:
        raise UsageError(f"--{given[0]} does not belong to --method {args.method}")
    missing = [n for n in names if getattr(args, n) is None]
    if missing:
        raise UsageError(f"--method {args.method} needs --{' --'.join(missing)}")
    check_output("--out", args.out, overwrite=args.overwrite)
    sets: dict[str, Any] = {}
    files: dict[str, Any] = {}  # the point files, for --calibration
    digests: set[str | None] = set()
    for name in names:
        if getattr(args, name) != "-":
            ps = files[name] = read_points(getattr(args, name))
            sets[name] = (ps.xyz_mm, ps.axes)
            digests.add(_calibration_of(ps.comments))
    live = [n for n in names if getattr(args, n) == "-"]
    if live:
        digest, taken = take_live(args, live)
        digests.add(digest)
        sets.update(taken)
    known = {d for d in digests if d is not None}
    if len(known) > 1:
        raise Failure(f"the points come from different calibrations: {', '.join(sorted(known))}")
    try:
        if args.method == "3-2-1":
            axes = sets["plane"][1]
            if axes is None:
                raise UsageError(f"--plane {args.plane}: has no stylus directions (ax,ay,az): "
                                 "they say which side of the plane the material is")  # fmt: skip
            frame = frame_321(sets["plane"][0], axes, sets["line"][0], sets["origin"][0])
        else:
            frame = frame_3point(sets["origin"][0], sets["x"][0], sets["xy"][0])
    except GeometryError as exc:  # points that do not determine a frame
        raise Failure(str(exc)) from None
    try:
        budget = frame_budget(args, names, files)
    except ValueError as exc:  # FileFormatError too
        raise UsageError(str(exc)) from None
    doc = frame_document(
        frame,
        args.method,
        calibration=next(iter(known), None),
        points={name: xyz for name, (xyz, _) in sets.items()},
        uncertainty=budget,
    )
    if args.overwrite:
        keep_backup(args.out)
    try:
        write_frame(args.out, doc)
    except OSError as exc:
        raise Failure(f"--out {args.out}: cannot write: {exc.strerror or exc}") from None
    print(describe_frame(doc, args.out))
    return 0


def frame_budget(
    args: argparse.Namespace, names: tuple[str, ...], files: Any
) -> dict[str, Any] | None:
    """With ``--calibration``, the origin's and the axes' u and U (the frame file keeps them).

    A ``FileFormatError`` (or ``ValueError``) says why there is none."""
    from idcmm.daemon.digitising.budget import frame_report

    if not args.calibration:
        return None
    if len(files) < len(names):
        raise ValueError("--calibration needs every feature from a point file (capture live ones)")
    return frame_report(args.method, [(n, files[n]) for n in names], args.calibration)


def describe_frame(doc: dict[str, Any], path: str) -> str:
    o = doc["origin_mm"]
    m = doc["matrix"]
    lines = [
        f"frame {path} ({doc['method']}, calibration "
        f"{doc['calibration'] or 'unknown: the point files do not name one'})",
        f"  origin (base mm)  ({o[0]:.3f}, {o[1]:.3f}, {o[2]:.3f})",
    ]
    for i, axis in enumerate("XYZ"):
        lines.append(f"  {axis} axis (base)     ({m[i][0]:.6f}, {m[i][1]:.6f}, {m[i][2]:.6f})")
    for name, r in doc["residuals"].items():
        lines.append(
            f"  {name:6s} n={r['n']:<3d} rms {r['rms_mm']:.4f} mm, form {r['form_mm']:.4f} mm"
        )
    from idcmm.daemon.digitising.budget import NO_CALIBRATION, budget_lines

    budget = doc.get("uncertainty")
    lines += budget_lines(budget) if budget else [f"  {NO_CALIBRATION}"]
    return "\n".join(lines)


def take_live(args: argparse.Namespace, names: list[str]) -> tuple[str | None, dict[str, Any]]:
    """Prompt for each feature and take its points with the pedal from the running daemon."""
    import numpy as np

    from idcmm.daemon.digitising.client import (
        Feed,
        PartTransform,
        no_daemon,
        open_viewer,
        query_status,
    )

    session, settings = open_viewer(args)
    try:
        status = query_status(session, args.arm)
        if status is None:
            raise Failure(no_daemon(args.arm, settings))
        digest = (status.get("calibration") or {}).get("digest")
        feed = Feed(session, args.arm)
        transform = PartTransform(None, args.ball_radius)
        out: dict[str, Any] = {}
        try:
            for name in names:
                least, most, what = LIVE[name]
                if name == "origin" and args.method == "3-point":
                    what = "point: the origin"
                more = "" if most == 1 else ", then the left pedal"
                print(f"{name}: take {least if most else f'at least {least}'} {what}{more}",
                      flush=True)  # fmt: skip
                xyz: list[Any] = []
                axes: list[Any] = []
                while most is None or len(xyz) < most:
                    item = feed.get(0.2)
                    if item is None:
                        continue
                    msg = item[1]
                    if msg["pedal"] == "left":
                        if len(xyz) >= least:
                            break
                        print(f"  {name} needs at least {least} points", flush=True)
                        continue
                    p, a = transform.apply(msg["tip_mm"], msg["axis"])
                    xyz.append(p)
                    axes.append(a)
                    print(f"  {name} #{len(xyz)} ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f})", flush=True)
                out[name] = (np.array(xyz), np.array(axes))
        finally:
            feed.close()
    finally:
        session.close()
    return digest, out
