"""The daemon's Zenoh entities for one arm: publishers, queryables, liveliness.

Quality of service, chosen per stream:

* ``tip`` — congestion control DROP: a live stream at line rate in which the
  newest sample matters. DROP only drops when Zenoh's transmit queue stays
  full (a stalled link, a starved machine); the reading loop must never block
  on the network, or the serial buffer would overflow instead. Not express:
  an express message takes a whole batch of the (two-batch) queue, so a
  starved transmit thread drops tips after a 1 ms wait, while batched tips
  share a batch; measured latency is the same either way (bench/pipeline.py).
* ``point`` and ``status`` — BLOCK, higher priority: rare messages a user
  must not lose.

The calibration queryable answers from bytes the service swaps whole, the
status queryable from a fresh status the service builds (it only reads), so
a reply on Zenoh's thread never sees half an update.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import zenoh

from idcmm.daemon.messages import Leaf, key

log = logging.getLogger(__name__)

JSON = zenoh.Encoding.APPLICATION_JSON


class Channels:
    """Everything ``idcmmd run`` declares under ``idcmm/<arm>/``; :meth:`close` undeclares it."""

    def __init__(self, session: zenoh.Session, arm: str) -> None:
        self.arm = arm
        self._status_key = key(arm, Leaf.STATUS)
        self._calibration_key = key(arm, Leaf.CALIBRATION)
        self._status_bytes = b"{}"
        self._calibration_bytes = b"{}"
        self._entities: list[Any] = []
        #: Builds a fresh status for a query (set by the service); else the last published one.
        self.status_provider: Callable[[], bytes] | None = None
        self.tip = self._keep(
            session.declare_publisher(
                key(arm, Leaf.TIP),
                encoding=JSON,
                congestion_control=zenoh.CongestionControl.DROP,
            )
        )
        self.point = self._keep(
            session.declare_publisher(
                key(arm, Leaf.POINT),
                encoding=JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
            )
        )
        self.status = self._keep(
            session.declare_publisher(
                self._status_key,
                encoding=JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.INTERACTIVE_LOW,
            )
        )
        self._keep(session.declare_queryable(self._status_key, self._reply_status))
        self._keep(session.declare_queryable(self._calibration_key, self._reply_calibration))
        self._keep(session.liveliness().declare_token(key(arm, Leaf.ALIVE)))

    def _keep(self, entity: Any) -> Any:
        self._entities.append(entity)
        return entity

    # ------------------------------------------------------------------ service side
    def publish_status(self, payload: bytes) -> None:
        self._status_bytes = payload
        self.status.put(payload)

    def set_calibration(self, payload: bytes) -> None:
        self._calibration_bytes = payload

    def close(self) -> None:
        """Undeclare in reverse order (the liveliness token first); idempotent."""
        while self._entities:
            entity = self._entities.pop()
            try:
                entity.undeclare()
            except zenoh.ZError as exc:  # the session may already be closed
                log.debug("undeclare %r: %s", entity, exc)

    # ------------------------------------------------------------ Zenoh's thread
    def _reply_status(self, query: zenoh.Query) -> None:
        provider = self.status_provider
        payload = provider() if provider is not None else self._status_bytes
        query.reply(self._status_key, payload, encoding=JSON)

    def _reply_calibration(self, query: zenoh.Query) -> None:
        query.reply(self._calibration_key, self._calibration_bytes, encoding=JSON)
