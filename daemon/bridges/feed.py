"""What a bridge hears from one daemon: its tips, pedal points, status and presence.

Both bridges (``idcmmd igtl``, ``idcmmd ros2``) subscribe to the same four things
under ``idcmm/<arm>/``: ``tip``, ``point``, ``status`` and the ``alive``
liveliness token. :class:`DaemonFeed` declares them and turns them into calls on
a :class:`FeedListener`, on Zenoh's threads; it also decides whether the arm is
*live*: tips are passed on only while the daemon is there and does not report
the arm disconnected, so a bridge never sends a stale pose that looks current.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from idcmm.daemon.messages import Leaf, State, key, state_of
from idcmm.daemon.signals import StopSignals

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Tip:
    """One published tip, the fields a bridge needs (mm, unit axis, wall clock ns)."""

    seq: int
    t_ns: int
    tip_mm: tuple[float, float, float]
    axis: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class FeedPoint:
    """One published pedal point."""

    seq: int
    t_ns: int
    pedal: str
    tip_mm: tuple[float, float, float]
    n: int


class FeedListener(Protocol):
    def on_tip(self, tip: Tip) -> None: ...
    def on_point(self, point: FeedPoint) -> None: ...
    def on_state(self, live: bool, why: str) -> None: ...


#: One arm's name, as ``idcmmd run`` accepts it (no key-expression wildcards).
_ARM_NAME = re.compile(r"^[A-Za-z0-9_\-.]+$")


def check_arm_name(name: str) -> str:
    """``name`` if it names one arm, else ``ValueError`` saying what is accepted."""
    if not _ARM_NAME.match(name):
        raise ValueError(
            f"--arm {name!r}: expected one arm's name (letters, digits, '_', '-', '.')"
        )
    return name


def _vec3(value: Any) -> tuple[float, float, float]:
    x, y, z = value
    return (float(x), float(y), float(z))


def parse_tip(payload: bytes) -> Tip:
    m = json.loads(payload)
    return Tip(int(m["seq"]), int(m["t_ns"]), _vec3(m["tip_mm"]), _vec3(m["axis"]))


def parse_point(payload: bytes) -> FeedPoint:
    m = json.loads(payload)
    return FeedPoint(
        int(m["seq"]), int(m["t_ns"]), str(m["pedal"]), _vec3(m["tip_mm"]), int(m["n"])
    )


def describe_status(status: dict[str, Any]) -> tuple[bool, str]:
    """(live, a one-line reason) for a daemon status message."""
    if state_of(status) is State.CONNECTED:
        return True, "connected"
    said = status.get("state", "?")
    why = status.get("last_error")
    return False, f"arm {said}: {why}" if why else f"arm {said}"


class DaemonFeed:
    """Subscriptions to ``idcmm/<arm>/...`` that call ``listener``; :meth:`close` undeclares."""

    def __init__(self, session: Any, arm: str, listener: FeedListener) -> None:
        self.arm = arm
        self.listener = listener
        self._lock = threading.Lock()
        self._present = False
        self._status_live: bool | None = None
        self._why = f"waiting for the daemon of arm {arm!r}"
        self.bad_messages = 0
        self._entities: list[Any] = [
            session.declare_subscriber(key(arm, Leaf.STATUS), self._on_status),
            session.liveliness().declare_subscriber(key(arm, Leaf.ALIVE), self._on_alive),
            session.declare_subscriber(key(arm, Leaf.POINT), self._on_point),
            session.declare_subscriber(key(arm, Leaf.TIP), self._on_tip),
        ]
        # The current state, for a bridge started after the daemon.
        for reply in session.liveliness().get(key(arm, Leaf.ALIVE), timeout=2.0):
            if reply.ok is not None:
                self._set(present=True)
        for reply in session.get(key(arm, Leaf.STATUS), timeout=2.0):
            if reply.ok is not None:
                self._on_status(reply.ok)
        self.listener.on_state(self.live, self._why)

    @property
    def live(self) -> bool:
        """Tips are passed on: the daemon is present and has not said the arm is down."""
        return self._present and self._status_live is not False

    @property
    def why(self) -> str:
        return self._why

    def _set(self, *, present: bool | None = None, status: tuple[bool, str] | None = None) -> None:
        with self._lock:
            before = (self.live, self._why)
            if present is not None:
                self._present = present
                if not present:
                    self._status_live = None
                    self._why = f"daemon of arm {self.arm!r} is gone"
                elif self._status_live is None:
                    self._why = "connected"
            if status is not None:
                self._status_live, self._why = status
                self._present = True
            after = (self.live, self._why)
        if after != before:
            log.info("arm %s: %s", self.arm, self._why)
            self.listener.on_state(*after)

    # ------------------------------------------------------------ Zenoh's threads
    def _on_alive(self, sample: Any) -> None:
        import zenoh

        self._set(present=sample.kind == zenoh.SampleKind.PUT)

    def _on_status(self, sample: Any) -> None:
        try:
            status = json.loads(sample.payload.to_bytes())
        except ValueError:
            self.bad_messages += 1
            return
        self._set(status=describe_status(status))

    def _on_tip(self, sample: Any) -> None:
        if not self.live:
            return
        try:
            tip = parse_tip(sample.payload.to_bytes())
        except (ValueError, KeyError, TypeError) as exc:
            self.bad_messages += 1
            log.debug("unreadable tip: %s", exc)
            return
        self.listener.on_tip(tip)

    def _on_point(self, sample: Any) -> None:
        try:
            point = parse_point(sample.payload.to_bytes())
        except (ValueError, KeyError, TypeError) as exc:
            self.bad_messages += 1
            log.warning("unreadable point from arm %s: %s", self.arm, exc)
            return
        self.listener.on_point(point)

    def close(self) -> None:
        while self._entities:
            entity = self._entities.pop()
            try:
                entity.undeclare()
            except Exception as exc:  # the session may already be closed
                log.debug("undeclare %r: %s", entity, exc)


# ------------------------------------------------------------- running a bridge
def run_until_stopped(
    seconds: float | None, failed: Callable[[], str | None] | None = None
) -> str | None:
    """Block until SIGTERM or SIGINT, ``seconds`` (if given) or a reason from ``failed()``.

    Returns that reason, or None for a normal stop. Signal handlers are restored.
    """
    with StopSignals() as stop:
        deadline = time.monotonic() + seconds if seconds else None
        while not stop.wait(0.5):
            why = failed() if failed is not None else None
            if why:
                return why
            if deadline is not None and time.monotonic() >= deadline:
                break
        return None
