"""The ROS 2 bridge: one daemon's stream as rmw_zenoh topics, with no ROS installed here.

The bridge is a ROS 2 node to every rmw_zenoh peer on the same Zenoh network
(``ros2 node list`` shows ``/<ns>/<node>``, ``ros2 topic echo /<ns>/stylus``
prints the poses): it declares the node's and both publishers' liveliness
tokens and publishes CDR samples with rmw_zenoh's attachment
(:mod:`.rmw_zenoh` holds the formats). Messages:

* ``/<ns>/stylus`` ``geometry_msgs/msg/PoseStamped``: every live tip (or at most
  ``rate_hz`` a second), position in metres, orientation the quaternion of the
  same stylus frame as the OpenIGTLink rotation (:mod:`.stylus_frame`);
* ``/<ns>/points`` ``geometry_msgs/msg/PointStamped``: each pedal point, metres.

Header stamps are the tip's (or press's) ``t_ns``; the attachment's source
timestamp is the time of publication, as rmw_zenoh's own publishers do. QoS:
reliable, volatile, keep-last 10 (what ``rclcpp`` gives by default, so every
subscriber matches). Nothing is published while the arm is not live.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

from idcmm.daemon.bridges import rmw_zenoh as rmw
from idcmm.daemon.bridges.feed import DaemonFeed, FeedPoint, Tip
from idcmm.daemon.bridges.stylus_frame import StylusFrame, quaternion_xyzw

log = logging.getLogger(__name__)

POSE = "geometry_msgs/msg/PoseStamped"
POINT = "geometry_msgs/msg/PointStamped"
ENCLAVE = "/"


@dataclass(frozen=True)
class Ros2Names:
    """Where the node and its topics live."""

    domain: int = 0
    namespace: str = "/idcmm"
    node: str = "idcmm_bridge"
    frame_id: str = "cmm_base"

    def __post_init__(self) -> None:
        if not 0 <= self.domain <= 232:
            raise ValueError(f"domain {self.domain}: expected 0 to 232 (ROS_DOMAIN_ID range)")
        object.__setattr__(self, "namespace", rmw.ros_namespace(self.namespace))
        rmw.check_ros_name(self.node, "node name")
        if not self.frame_id:
            raise ValueError("frame id: must not be empty")


class RosPublisher:
    """One rmw_zenoh publisher: a Zenoh publisher, its token, GID and sequence numbers."""

    def __init__(
        self, session: Any, names: Ros2Names, zid: str, entity_id: int, leaf: str, msgtype: str
    ) -> None:
        import zenoh

        self.msgtype = msgtype
        self.topic = rmw.topic_name(names.namespace, leaf)
        self.keyexpr = rmw.data_keyexpr(names.domain, self.topic, msgtype)
        self.token_keyexpr = rmw.publisher_token(
            names.domain, zid, 0, entity_id, ENCLAVE, names.namespace, names.node,
            self.topic, msgtype, rmw.Qos(),
        )  # fmt: skip
        self.gid = rmw.gid_of(self.token_keyexpr)
        self._seq = 0
        self._lock = threading.Lock()
        # rmw_zenoh: reliable + keep-last → reliable transport, congestion control DROP
        self._pub = session.declare_publisher(
            self.keyexpr,
            congestion_control=zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self._token = session.liveliness().declare_token(self.token_keyexpr)

    def publish(self, message: Any) -> int:
        """Serialise ``message`` to CDR and put it with its attachment; returns the sequence no."""
        payload = bytes(rmw.typestore().serialize_cdr(message, self.msgtype))
        with self._lock:
            self._seq += 1
            seq = self._seq
            self._pub.put(payload, attachment=rmw.attachment(seq, time.time_ns(), self.gid))
        return seq

    @property
    def published(self) -> int:
        return self._seq

    def close(self) -> None:
        for entity in (self._token, self._pub):
            try:
                entity.undeclare()
            except Exception as exc:  # the session may already be closed
                log.debug("undeclare %r: %s", entity, exc)


class Ros2Bridge:
    """Feed listener that republishes tips and points; :meth:`close` undeclares everything."""

    def __init__(
        self, session: Any, arm: str, names: Ros2Names | None = None, *, rate_hz: float = 0.0
    ) -> None:
        self.names = names or Ros2Names()
        self.min_period_ns = int(1e9 / rate_hz) if rate_hz > 0 else 0
        self._last_pub_ns = 0
        self.frame = StylusFrame()
        self._lock = threading.Lock()
        self._live = False  # as last reported by the feed, under _lock
        ts = rmw.typestore()
        self._types = {n: ts.types[n] for n in (
            "builtin_interfaces/msg/Time", "std_msgs/msg/Header", "geometry_msgs/msg/Point",
            "geometry_msgs/msg/Quaternion", "geometry_msgs/msg/Pose", POSE, POINT,
        )}  # fmt: skip
        zid = str(session.info.zid())
        self.node_keyexpr = rmw.node_token(
            self.names.domain, zid, 0, ENCLAVE, self.names.namespace, self.names.node
        )
        self._node_token = session.liveliness().declare_token(self.node_keyexpr)
        self.stylus = RosPublisher(session, self.names, zid, 1, "stylus", POSE)
        self.points = RosPublisher(session, self.names, zid, 2, "points", POINT)
        self.feed = DaemonFeed(session, arm, self)

    def _header(self, t_ns: int) -> Any:
        t = self._types
        sec, nanosec = divmod(t_ns, 1_000_000_000)
        stamp = t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
        return t["std_msgs/msg/Header"](stamp=stamp, frame_id=self.names.frame_id)

    def _point(self, mm: tuple[float, float, float]) -> Any:
        x, y, z = (v / 1000.0 for v in mm)
        return self._types["geometry_msgs/msg/Point"](x=x, y=y, z=z)

    def pose_message(self, tip: Tip) -> Any:
        """The PoseStamped of ``tip`` (advances the stylus frame)."""
        t = self._types
        qx, qy, qz, qw = quaternion_xyzw(self.frame.rotation(tip.axis))
        pose = t["geometry_msgs/msg/Pose"](
            position=self._point(tip.tip_mm),
            orientation=t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        )
        return t[POSE](header=self._header(tip.t_ns), pose=pose)

    # ------------------------------------------------------------ FeedListener
    def on_tip(self, tip: Tip) -> None:
        with self._lock:
            if not self._live:
                return
            if self.min_period_ns and tip.t_ns - self._last_pub_ns < self.min_period_ns:
                return
            self._last_pub_ns = tip.t_ns
            self.stylus.publish(self.pose_message(tip))

    def on_point(self, point: FeedPoint) -> None:
        msg = self._types[POINT](header=self._header(point.t_ns), point=self._point(point.tip_mm))
        self.points.publish(msg)

    def on_state(self, live: bool, why: str) -> None:
        with self._lock:
            self._live = live
        log.debug("arm %s: live=%s", why, live)

    def close(self) -> None:
        self.feed.close()
        self.points.close()
        self.stylus.close()
        try:
            self._node_token.undeclare()
        except Exception as exc:
            log.debug("undeclare node token: %s", exc)
