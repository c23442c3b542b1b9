"""``idcmmd capture``: a running daemon's digitised points, into a file.

Every pedal point of the arm goes to ``--out`` (format from the extension:
.csv, .xyz, .ply, .jsonl), each one on disk before its line is shown, so
Ctrl-C (or a crash) leaves a complete file. ``--auto-mm D`` also adds a
point every D mm of tip travel while a pedal is held (scanning a curve).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from idcmm.daemon.argtypes import integer, millimetres, positive_mm
from idcmm.daemon.config import add_zenoh_arguments
from idcmm.daemon.console import stdout_closed
from idcmm.daemon.errors import Failure, UsageError
from idcmm.daemon.messages import Leaf, State, state_of
from idcmm.daemon.outputs import OutputError, check_output, keep_backup
from idcmm.daemon.signals import StopSignals

if TYPE_CHECKING:
    from idcmm.daemon.commands import Subparsers
    from idcmm.daemon.digitising.client import PartTransform
    from idcmm.daemon.digitising.pointfiles import CapturedPoint, PointWriter

NAME = "idcmmd capture"


def register(subparsers: Subparsers) -> None:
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
    p.add_argument("--count", type=integer(minimum=1), metavar="N", help="stop after N points")
    p.add_argument(
        "--auto-mm",
        type=positive_mm,
        metavar="D",
        help="while a pedal is held, also add a point every D mm of tip travel (scanning)",
    )
    p.add_argument(
        "--frame", metavar="FRAME.json", help="write part coordinates of this frame file"
    )
    p.add_argument(
        "--ball-radius",
        type=millimetres,
        default=0.0,
        metavar="R",
        help="move each point R mm along the stylus, from the ball's centre to its contact "
        "point (for points taken with the stylus normal to the surface)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace FILE if it exists (the old one is kept as FILE.bak)",
    )
    add_zenoh_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from idcmm.daemon.digitising.client import PartTransform, no_daemon, open_viewer, query_status
    from idcmm.daemon.digitising.framefile import read_frame
    from idcmm.daemon.digitising.pointfiles import PointWriter, format_of

    out = Path(args.out)
    try:
        format_of(out)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if "*" in args.arm or "$" in args.arm:
        raise UsageError("--arm must name one arm (no patterns): points of two arms do not mix")
    check_output("--out", out, overwrite=args.overwrite)
    frame = frame_doc = None
    if args.frame:
        frame, frame_doc = read_frame(args.frame)
    session, settings = open_viewer(args)
    try:
        status = query_status(session, args.arm)
        if status is None:
            raise Failure(no_daemon(args.arm, settings))
        digest = (status.get("calibration") or {}).get("digest")
        state = state_of(status)
        if state is not State.CONNECTED:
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
        if args.overwrite:
            keep_backup(out)
        try:
            writer = PointWriter(out, comments, overwrite=args.overwrite)
        except OSError as exc:
            raise OutputError(f"--out {out}: cannot create: {exc.strerror or exc}") from None
        with writer:
            transform = PartTransform(frame, args.ball_radius)
            return _collect(session, args, writer, transform, state)
    finally:
        session.close()


def _collect(
    session: Any,
    args: argparse.Namespace,
    writer: PointWriter,
    transform: PartTransform,
    state: State | None,
) -> int:
    """Points into ``writer`` until --count, a stop signal or a closed stdout."""
    from idcmm.daemon.digitising.client import Feed, StateWatch

    feed = Feed(session, args.arm, tips=args.auto_mm is not None, status=True)
    watch = StateWatch(state)
    live = Live(sys.stdout)
    scan = Scanner(args.auto_mm) if args.auto_mm else None
    print(f"capturing points of {args.arm} into {writer.path} (Ctrl-C ends)", flush=True)
    try:
        with StopSignals() as stop:
            while not stop.is_set() and (args.count is None or writer.count < args.count):
                if stdout_closed():  # `capture | head`: the output ends, the file is complete
                    break
                item = feed.get(0.2)
                if item is None:
                    continue
                leaf, msg = item
                if leaf == Leaf.STATUS:
                    said = watch.change(msg)
                    if said:
                        live.end()
                        print(f"{NAME}: {said}", file=sys.stderr, flush=True)
                    continue
                point = _point(leaf, msg, scan, transform, writer.count + 1)
                if point is not None:
                    writer.add(point)  # on disk before it is shown
                    live.show(point, writer.count)
    except OSError as exc:
        live.end()
        raise Failure(f"writing {writer.path} failed: {exc.strerror or exc} "
                      f"({writer.count} points are in it)") from None  # fmt: skip
    finally:
        feed.close()
    live.end()
    where = sys.stderr if stdout_closed() else sys.stdout
    print(f"{writer.count} points in {writer.path}", file=where, flush=True)
    return 0


def _point(
    leaf: str,
    msg: dict[str, Any],
    scan: Scanner | None,
    transform: PartTransform,
    n: int,
) -> CapturedPoint | None:
    """The point a ``point`` message (a pedal press) or a ``tip`` (a scan step) makes, if any."""
    from idcmm.daemon.digitising.client import scatter_mm
    from idcmm.daemon.digitising.pointfiles import CapturedPoint, PointKind

    if leaf == Leaf.TIP:
        pedal = scan.feed(msg) if scan else None
        if pedal is None:
            return None
        kind, tip, axis, std, samples = PointKind.SCAN, msg["tip_mm"], msg["axis"], 0.0, 1
    else:
        kind, pedal, tip, axis = PointKind.PRESS, msg["pedal"], msg["tip_mm"], msg["axis"]
        std, samples = scatter_mm(msg["std_mm"]), msg["n"]
    p, a = transform.apply(tip, axis)
    return CapturedPoint(
        n, msg["t_ns"], kind, pedal, p, a, std, samples, **transform.uncertainty(msg)
    )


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

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self._open = False

    def show(self, p: CapturedPoint, count: int) -> None:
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
