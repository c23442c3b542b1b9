"""``idcmmd capture``: a running daemon's digitised points, into a file.

Every pedal point of the arm goes to ``--out`` (format from the extension:
.csv, .xyz, .ply, .jsonl), each one on disk before its line is shown, so
Ctrl-C (or a crash) leaves a complete file. ``--auto-mm D`` also adds a
point every D mm of tip travel while a pedal is held (scanning a curve).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from idcmm.daemon.config import add_zenoh_arguments

NAME = "idcmmd capture"


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "capture",
        help="write the digitised points of a running daemon to a file",
        description="Write every pedal point of a running daemon to a file (CSV, XYZ, PLY or "
        "JSON lines, by the extension). Each point is on disk before it is shown; Ctrl-C ends "
        "the capture and leaves a complete file.",
    )
    p.add_argument(
        "--out",
        required=True,
        metavar="FILE",
        help="the file to write: .csv, .xyz, .ply (with normals) or .jsonl",
    )
    p.add_argument("--arm", default="arm0", metavar="NAME", help="the arm's name (default arm0)")
    p.add_argument("--count", type=int, metavar="N", help="stop after N points")
    p.add_argument(
        "--auto-mm",
        type=float,
        metavar="D",
        help="while a pedal is held, also add a point every D mm of tip travel (scanning)",
    )
    p.add_argument(
        "--frame", metavar="FRAME.json", help="write part coordinates of this frame file"
    )
    p.add_argument(
        "--ball-radius",
        type=float,
        default=0.0,
        metavar="R",
        help="move each point R mm along the stylus, from the ball's centre to its contact "
        "point (for points taken with the stylus normal to the surface)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace FILE if it exists")
    add_zenoh_arguments(p)
    p.set_defaults(run=run)


def _fail(message: str, code: int) -> int:
    print(f"{NAME}: {message}", file=sys.stderr)
    return code


def check_output(path: Path, *, overwrite: bool) -> str | None:
    """Why ``path`` cannot be written (before anything is collected), or None."""
    folder = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        return f"--out {path}: is a folder"
    if path.exists() and not overwrite:
        return f"--out {path}: exists (choose another name, or --overwrite)"
    if not folder.is_dir():
        return f"--out {path}: the folder {folder} does not exist"
    if not os.access(folder, os.W_OK):
        return f"--out {path}: the folder {folder} is not writable"
    return None


def run(args: argparse.Namespace) -> int:
    from idcmm.calibration.fileio import FileFormatError
    from idcmm.daemon.config import ConfigError
    from idcmm.daemon.digitising.client import PartTransform, no_daemon, open_viewer, query_status
    from idcmm.daemon.digitising.framefile import read_frame
    from idcmm.daemon.digitising.pointfiles import PointWriter, format_of

    out = Path(args.out)
    try:
        format_of(out)
    except ValueError as exc:
        return _fail(str(exc), 2)
    if args.count is not None and args.count < 1:
        return _fail("--count must be at least 1", 2)
    if args.auto_mm is not None and not args.auto_mm > 0:
        return _fail("--auto-mm must be a positive distance in mm", 2)
    if args.ball_radius < 0:
        return _fail("--ball-radius must not be negative", 2)
    if "*" in args.arm or "$" in args.arm:
        return _fail("--arm must name one arm (no patterns): points of two arms do not mix", 2)
    problem = check_output(out, overwrite=args.overwrite)
    if problem:
        return _fail(problem, 2)
    frame = frame_doc = None
    if args.frame:
        try:
            frame, frame_doc = read_frame(args.frame)
        except FileFormatError as exc:
            return _fail(str(exc), 2)
    try:
        session, settings = open_viewer(args)
    except ConfigError as exc:
        return _fail(str(exc), 2)
    try:
        status = query_status(session, args.arm)
        if status is None:
            return _fail(no_daemon(args.arm, settings), 1)
        digest = (status.get("calibration") or {}).get("digest")
        if status.get("state") != "connected":
            why = f" ({status['last_error']})" if status.get("last_error") else ""
            print(f"{NAME}: the arm is {status.get('state')}{why}; points come when it is "
                  "connected", file=sys.stderr, flush=True)  # fmt: skip
        comments = {
            "idcmm capture": f"arm {args.arm}, calibration {digest}",
            "coordinates": f"part frame {args.frame}" if args.frame else "base frame of the arm",
            "ball_radius_mm": (
                f"{args.ball_radius:g} (points moved from the ball's centre along the stylus)"
                if args.ball_radius
                else "0 (points are the tip as calibrated)"
            ),
            "axis": "unit stylus direction, handle towards tip",
            "u_mm": "standard uncertainty per axis (calibration, joints, averaging, ball); "
            "joint_deg: the mean readings, for idcmmd reprocess",
        }
        if frame_doc is not None and frame_doc.calibration not in (None, digest):
            print(
                f"{NAME}: warning: the frame was made with calibration {frame_doc.calibration}, "
                f"the daemon uses {digest}",
                file=sys.stderr,
            )
        try:
            writer = PointWriter(out, comments, overwrite=args.overwrite)
        except OSError as exc:
            return _fail(f"--out {out}: cannot create: {exc.strerror or exc}", 2)
        with writer:
            transform = PartTransform(frame, args.ball_radius)
            return _collect(session, args, writer, transform, status)
    finally:
        session.close()


def _collect(
    session: Any, args: argparse.Namespace, writer: Any, transform: Any, status: dict[str, Any]
) -> int:
    from idcmm.daemon.digitising.client import Feed, StateWatch, scatter_mm
    from idcmm.daemon.digitising.pointfiles import CapturedPoint

    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGTERM, signal.SIGINT)}
    feed = Feed(session, args.arm, tips=args.auto_mm is not None, status=True)
    state = StateWatch(status.get("state"))
    live = Live(sys.stdout)
    scan = Scanner(args.auto_mm) if args.auto_mm else None
    print(f"capturing points of {args.arm} into {writer.path} (Ctrl-C ends)", flush=True)
    try:
        while not stop.is_set() and (args.count is None or writer.count < args.count):
            item = feed.get(0.2)
            if item is None:
                continue
            leaf, msg = item
            if leaf == "status":
                said = state.change(msg)
                if said:
                    live.end()
                    print(f"{NAME}: {said}", file=sys.stderr, flush=True)
                continue
            if leaf == "tip":
                taken = scan.feed(msg) if scan else None
                if taken is None:
                    continue
                kind, pedal, tip, axis, std, samples = (
                    "scan",
                    taken,
                    msg["tip_mm"],
                    msg["axis"],
                    0.0,
                    1,
                )
            else:
                kind, pedal, tip, axis = "press", msg["pedal"], msg["tip_mm"], msg["axis"]
                std, samples = scatter_mm(msg["std_mm"]), msg["n"]
            p, a = transform.apply(tip, axis)
            point = CapturedPoint(
                writer.count + 1, msg["t_ns"], kind, pedal, p, a, std, samples,
                **transform.uncertainty(msg),
            )  # fmt: skip
            writer.add(point)  # on disk before it is shown
            live.show(point, writer.count)
    except OSError as exc:
        live.end()
        return _fail(f"writing {writer.path} failed: {exc.strerror or exc} "
                     f"({writer.count} points are in it)", 1)  # fmt: skip
    finally:
        feed.close()
        for s, h in old.items():
            signal.signal(s, h)
    live.end()
    print(f"{writer.count} points in {writer.path}", flush=True)
    return 0


class Scanner:
    """A point every ``step_mm`` of tip travel while a pedal is held (from the tip stream)."""

    def __init__(self, step_mm: float) -> None:
        self.step_mm = step_mm
        self._last: list[float] | None = None

    def feed(self, tip: dict[str, Any]) -> str | None:
        """The pedal's name if this tip is to be added, else None."""
        buttons = int(tip.get("buttons", 0))
        if not buttons & 0x03:
            self._last = None
            return None
        p = tip["tip_mm"]
        if self._last is not None:
            d2 = sum((a - b) ** 2 for a, b in zip(p, self._last, strict=True))
            if d2 < self.step_mm * self.step_mm:
                return None
        self._last = p
        return "right" if buttons & 0x01 else "left"


class Live:
    """One line that shows the count and the last point (rewritten on a terminal)."""

    def __init__(self, stream: Any) -> None:
        self.stream = stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self._open = False

    def show(self, p: Any, count: int) -> None:
        x, y, z = p.tip_mm
        text = f"{count:5d} points  last #{p.n} {p.kind:5s} ({x:10.3f}, {y:10.3f}, {z:10.3f}) mm"
        if self.tty:
            self.stream.write("\r" + text + "\x1b[K")
            self._open = True
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def end(self) -> None:
        if self._open:
            self.stream.write("\n")
            self.stream.flush()
            self._open = False
