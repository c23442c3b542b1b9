"""``idcmmd watch``: the first thing to run to see the daemon work.

Subscribes to ``idcmm/<arm>/tip``, ``point`` and ``status`` (every arm with
``--arm '*'``, the default) and prints, twice a second, one line per arm: the
latest tip, the tip rate seen here, the daemon's state; every digitised
point gets a line of its own as it arrives. ``--points`` prints only points;
``--frame`` shows part coordinates. When no daemon answers within 3 s it says
so, naming the endpoint, and keeps waiting; a disconnected arm's line shows
the daemon's last error; a calibration reload the daemon refused, a daemon
measuring with the arm's own uncalibrated model, and a calibration due for
recalibration (its last ``idcmmd check`` failed, or none passed within
``check_period_days``; the line shows its age and last check) are said on stderr.
Zenoh callbacks only store the newest message; this thread prints, and ends
when its stdout is closed (``watch | head``).
"""

from __future__ import annotations

import argparse
import json
import queue
import re
import sys
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from idcmm.daemon.calspec import is_arm
from idcmm.daemon.config import (
    DEFAULT_ENDPOINT,
    add_zenoh_arguments,
    endpoints_of,
    open_zenoh,
    viewer_settings,
)
from idcmm.daemon.console import stdout_closed
from idcmm.daemon.errors import UsageError
from idcmm.daemon.messages import Leaf, State, key, state_of
from idcmm.daemon.signals import StopSignals

if TYPE_CHECKING:
    from idcmm.daemon.commands import Subparsers

REFRESH_S = 0.5


def register(subparsers: Subparsers) -> None:
    p = subparsers.add_parser(
        "watch",
        help="show live tips, points and status of running daemons",
        description=f"Subscribe to idcmm/<arm>/... (connects to {DEFAULT_ENDPOINT} by default).",
    )
    p.add_argument(
        "--arm", default="*", metavar="NAME", help="arm name or pattern (left-*), * for all"
    )
    p.add_argument("--points", action="store_true", help="print digitised points only")
    p.add_argument("--seconds", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--frame", metavar="FRAME.json", help="show part coordinates of this frame file")
    add_zenoh_arguments(p)
    p.set_defaults(run=run)


class _Board:
    """Newest tip and status per arm, tip counts for the rate; filled on Zenoh's thread."""

    def __init__(self) -> None:
        self.tips: dict[str, dict[str, Any]] = {}
        self.counts: dict[str, int] = {}
        self.status: dict[str, dict[str, Any]] = {}
        self.points: queue.SimpleQueue[tuple[str, dict[str, Any]]] = queue.SimpleQueue()
        #: anything at all arrived (a tip, a point, a status): a daemon answers
        self.heard = False

    def on_sample(self, sample: Any) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) != 3:
            return
        _, arm, leaf = parts
        try:
            msg = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if not isinstance(msg, dict):
            return
        self.heard = True
        if leaf == Leaf.TIP:
            self.tips[arm] = msg
            self.counts[arm] = self.counts.get(arm, 0) + 1
        elif leaf == Leaf.STATUS:
            self.status[arm] = msg
        elif leaf == Leaf.POINT:
            self.points.put((arm, msg))


def _fmt3(v: Sequence[float] | None) -> str:
    return "(" + ", ".join(f"{x:9.3f}" for x in v) + ")" if v else "(no data)"


def _part(frame: Any, tip: Any) -> Any:
    return frame.apply(tip)[0].tolist() if frame is not None and tip else tip


def _state(st: dict[str, Any]) -> str:
    state = state_of(st)
    if state is None:
        return str(st.get("state", "?"))
    if state is State.DISCONNECTED and st.get("last_error"):
        return f"{state.value} ({st['last_error']})"
    return state.value


def calibration_label(status: dict[str, Any], tip: dict[str, Any]) -> str:
    """``cal DIGEST`` for the arm's line, marked when it is the arm's own nominal model
    or when the daemon refused a reload (the old calibration still in force)."""
    cal = status.get("calibration") or {}
    text = f"cal {cal.get('digest', tip.get('calibration', '?'))}"
    if is_arm(cal.get("source")):
        text += " UNCALIBRATED (the arm's own nominal model)"
    if cal.get("error"):
        text += " (reload refused)"
    return text + calibration_note(cal)


def calibration_note(cal: Any) -> str:
    """The calibration's age and latest check for the arm's line, and RECALIBRATE with why."""
    if not isinstance(cal, dict):
        return ""
    parts = []
    if isinstance(cal.get("age_days"), int | float):
        parts.append(f"{cal['age_days']:.0f} d old")
    last = cal.get("last_check")
    if isinstance(last, dict):
        parts.append(f"checked {str(last.get('time', '?'))[:10]} {last.get('verdict', '?')}")
    elif "last_check" in cal:
        parts.append("never checked")
    note = f" ({', '.join(parts)})" if parts else ""
    if cal.get("recalibrate"):
        note += "  RECALIBRATE"
    return note


class Notices:
    """What the daemon's status says about its calibration, each said once on stderr."""

    def __init__(self) -> None:
        self._said: dict[tuple[str, str], str] = {}

    def lines(self, arm: str, status: dict[str, Any]) -> list[str]:
        cal = status.get("calibration") or {}
        found = {
            "source": "measuring UNCALIBRATED with the arm's own nominal model "
            "(--calibration arm): tips can be millimetres off"
            if is_arm(cal.get("source"))
            else "",
            "error": f"a calibration reload was refused; {cal.get('digest')} stays in force: "
            f"{cal['error']}"
            if cal.get("error")
            else "",
            "warning": f"calibration warning: {cal['warning']}" if cal.get("warning") else "",
            "recalibrate": f"RECALIBRATE: {cal['recalibrate']}" if cal.get("recalibrate") else "",
        }
        out = []
        for kind, text in found.items():
            if text and self._said.get((arm, kind)) != text:
                out.append(f"idcmmd watch: {arm}: {text}")
            self._said[(arm, kind)] = text
        return out


def run(args: argparse.Namespace) -> int:
    import zenoh

    from idcmm.daemon.digitising.client import STATUS_TIMEOUT_S, scatter_mm

    frame = None
    if args.frame:
        from idcmm.daemon.digitising.framefile import read_frame

        frame, _ = read_frame(args.frame)
    arm = args.arm if args.arm == "*" else re.sub(r"(?<!\$)\*", "$*", args.arm)  # left-* → left-$*
    try:
        zenoh.KeyExpr(key(arm, Leaf.TIP))
    except zenoh.ZError as exc:
        raise UsageError(f"--arm {args.arm!r} is not a usable name or pattern: {exc}") from None
    settings = viewer_settings(args)
    board = _Board()
    notices = Notices()
    leaves = (Leaf.POINT, Leaf.STATUS) if args.points else (Leaf.TIP, Leaf.POINT, Leaf.STATUS)
    subs = []
    with StopSignals() as stop:
        session = open_zenoh(settings)
        try:
            subs = [session.declare_subscriber(key(arm, leaf), board.on_sample) for leaf in leaves]
            for reply in session.get(key(arm, Leaf.STATUS), timeout=2.0):
                if reply.ok is not None:
                    board.on_sample(reply.ok)
            where = endpoints_of(settings).reached_via()
            coords = f" in part coordinates of {args.frame}" if frame is not None else ""
            print(f"watching {key(arm, '*')} via {where}{coords}", flush=True)
            started = time.monotonic()
            deadline = started + args.seconds if args.seconds else None
            silent = True
            last_counts: dict[str, int] = {}
            last_t = time.monotonic()
            while not stop.wait(REFRESH_S) and not stdout_closed():
                now = time.monotonic()
                if silent and not board.heard and now - started >= STATUS_TIMEOUT_S:
                    print(
                        f"idcmmd watch: no daemon answers for {key(arm, '*')} via {where} after "
                        f"{STATUS_TIMEOUT_S:.0f} s: is `idcmmd run` running there (and --arm the "
                        "same name)? Still waiting; Ctrl-C stops.",
                        file=sys.stderr,
                        flush=True,
                    )
                    silent = False
                for name in sorted(board.status):
                    for line in notices.lines(name, board.status[name]):
                        print(line, file=sys.stderr, flush=True)
                while not board.points.empty():
                    name, p = board.points.get()
                    where_mm = _fmt3(_part(frame, p["tip_mm"]))
                    # per-axis scatter is the base frame's; in part axes only its size is kept
                    spread = (
                        _fmt3(p["std_mm"]) if frame is None else f"{scatter_mm(p['std_mm']):.3f}"
                    )
                    print(
                        f"{name} POINT #{p['seq']} {p['pedal']:5s} {where_mm} mm ± {spread} "
                        f"n={p['n']}",
                        flush=True,
                    )
                if not args.points:
                    for name in sorted(set(board.tips) | set(board.status)):
                        n = board.counts.get(name, 0)
                        rate = (n - last_counts.get(name, 0)) / (now - last_t)
                        last_counts[name] = n
                        st = board.status.get(name, {})
                        tip = board.tips.get(name, {})
                        print(
                            f"{name} {_state(st):12s} tip "
                            f"{_fmt3(_part(frame, tip.get('tip_mm')))} mm {rate:6.1f} Hz  "
                            f"points {st.get('points', 0)}  {calibration_label(st, tip)}",
                            flush=True,
                        )
                last_t = now
                if deadline is not None and now >= deadline:
                    break
        finally:
            for sub in subs:
                sub.undeclare()
            session.close()
    return 0
