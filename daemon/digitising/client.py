"""Digitising from a running daemon: the pieces ``capture``, ``frame`` and ``watch`` share.

A viewer session connects to the daemon's endpoint (a peer that does not
listen, like ``watch``), asks the daemon's ``status`` queryable first (so a
missing daemon is reported after a few seconds, naming the endpoint, rather
than waited on in silence), then feeds ``point`` (and, for ``--auto-mm``,
``tip``) messages into one queue that the command's own thread reads.
Zenoh's callbacks only enqueue.

:class:`PartTransform` turns a base-frame point into what is written: moved
by the ball radius along the stylus direction (handle → tip, so from the
ball's centre to its contact point when the stylus is normal to the
surface), then into part coordinates; and the daemon's covariance of the
tip with it: the ball's radius uncertainty added along the stylus (the
stylus direction's own is ``radius × tilt``, well below a micrometre), then
rotated into the part's axes. The part frame itself is taken as defined:
its own uncertainty (``frame define`` reports it) is not in the points'.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from idcmm.calibration.geometry import Frame
from idcmm.calibration.uncertainty import BALL_FORM_MM
from idcmm.daemon.config import ZenohSettings, endpoints_of, open_zenoh, viewer_settings
from idcmm.daemon.messages import Leaf, State, key, state_of

if TYPE_CHECKING:
    import zenoh

#: How long a viewer waits for the daemon's status before saying there is none.
STATUS_TIMEOUT_S = 3.0


def open_viewer(args: argparse.Namespace) -> tuple[zenoh.Session, ZenohSettings]:
    """A session that connects to the daemon (``--connect``, default the local one)."""
    settings = viewer_settings(args)
    return open_zenoh(settings), settings


def query_status(
    session: Any, arm: str, timeout: float = STATUS_TIMEOUT_S
) -> dict[str, Any] | None:
    """The daemon's status for ``arm`` (the first reply), or None if none answered."""
    for reply in session.get(key(arm, Leaf.STATUS), timeout=timeout):
        if reply.ok is not None:
            try:
                return json.loads(reply.ok.payload.to_bytes())
            except ValueError:
                continue
    return None


def no_daemon(arm: str, settings: ZenohSettings) -> str:
    return (
        f"no daemon answers for arm {arm!r} via {endpoints_of(settings).reached_via()} within "
        f"{STATUS_TIMEOUT_S:.0f} s: is `idcmmd run` running there (and --arm the same name)?"
    )


class Feed:
    """``point`` (and ``tip``, ``status``) messages of one arm in arrival order:
    ``(leaf, message)``."""

    def __init__(self, session: Any, arm: str, *, tips: bool = False, status: bool = False) -> None:
        self.queue: queue.SimpleQueue[tuple[str, dict[str, Any]]] = queue.SimpleQueue()
        leaves = (Leaf.POINT, *((Leaf.TIP,) if tips else ()), *((Leaf.STATUS,) if status else ()))
        self._subs = [session.declare_subscriber(key(arm, leaf), self._on) for leaf in leaves]

    def _on(self, sample: Any) -> None:
        leaf = str(sample.key_expr).rsplit("/", 1)[-1]
        try:
            self.queue.put((leaf, json.loads(sample.payload.to_bytes())))
        except ValueError:
            return

    def get(self, timeout: float) -> tuple[str, dict[str, Any]] | None:
        try:
            return self.queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


@dataclass(frozen=True)
class PartTransform:
    """Ball compensation along the stylus, then part coordinates (either may be absent)."""

    frame: Frame | None = None
    ball_radius_mm: float = 0.0

    def apply(
        self, tip_mm: list[float], axis: list[float]
    ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        p = np.asarray(tip_mm, dtype=np.float64)
        a = np.asarray(axis, dtype=np.float64)
        if self.ball_radius_mm:
            p = p + self.ball_radius_mm * a
        if self.frame is not None:
            p = self.frame.apply(p)[0]
            a = self.frame.apply_direction(a)[0]
        return _t3(p), _t3(a)

    def uncertainty(self, msg: dict[str, Any]) -> dict[str, Any]:
        """A point or tip message's ``joint_deg``, ``u_mm``, ``cov_mm2``, ``u_note``, as written."""
        joints = msg.get("joint_deg")
        out: dict[str, Any] = {"joint_deg": tuple(joints) if joints else None}
        cov_msg = msg.get("cov_mm2")
        if cov_msg is None:
            return {**out, "u_note": msg.get("u_note")}
        cov = np.asarray(cov_msg, dtype=np.float64)
        a = np.asarray(msg["axis"], dtype=np.float64)
        if self.ball_radius_mm:
            cov = cov + BALL_FORM_MM**2 * np.outer(a, a)
        if self.frame is not None:
            r = self.frame.matrix[:3, :3]
            cov = r @ cov @ r.T
        u = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        return {**out, "u_mm": _t3(u), "cov_mm2": tuple(_t3(row) for row in cov)}


def _t3(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


class StateWatch:
    """Says when the arm behind the daemon goes away and comes back (from ``status``)."""

    def __init__(self, state: State | None) -> None:
        self.state = state

    def change(self, status: dict[str, Any]) -> str | None:
        """A line to show when the state changed to or from connected, else None."""
        state = state_of(status)
        before, self.state = self.state, state
        if state is before:
            return None
        if state is State.DISCONNECTED:
            why = status.get("last_error") or "no reason given"
            return f"the arm is disconnected ({why}); points resume when it is back"
        if state is State.CONNECTED and before is not None:
            return "the arm is connected again"
        return None


def scatter_mm(std_mm: list[float]) -> float:
    """One number for a point's per-axis standard deviations: their root sum of squares."""
    return math.sqrt(sum(s * s for s in std_mm))
