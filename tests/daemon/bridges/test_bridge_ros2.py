"""``idcmmd ros2`` end to end: a real daemon on the emulator, the bridge on its own Zenoh
session, and a test session that listens the way an rmw_zenoh subscriber does (exact
data key expression, liveliness tokens, attachment) and decodes with rosbags."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest
from bridge_helpers import ARM, running_daemon
from daemon_helpers import endpoint, free_port, idcmmd, session, wait_for

from idcmm.daemon.bridges import rmw_zenoh as rmw
from idcmm.daemon.bridges.ros2 import POINT, POSE, Ros2Bridge, Ros2Names
from idcmm.daemon.bridges.stylus_frame import quaternion_xyzw

POSE_HASH = "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    with running_daemon(tmp_path_factory.mktemp("ros2")) as d:
        yield d


class Listener:
    """Samples on one data key expression: (payload, attachment) in arrival order."""

    def __init__(self, sess, keyexpr: str) -> None:
        self.samples: list[tuple[bytes, bytes | None]] = []
        self._sub = sess.declare_subscriber(keyexpr, self._on)

    def _on(self, s) -> None:
        att = s.attachment.to_bytes() if s.attachment is not None else None
        self.samples.append((s.payload.to_bytes(), att))

    def close(self) -> None:
        self._sub.undeclare()


def _matrix(q) -> np.ndarray:
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_every_pose_and_point_decodes_to_the_daemons_samples(daemon):
    names = Ros2Names(domain=0, namespace=f"/t{ARM}", frame_id="arm_base")
    pose_key = rmw.data_keyexpr(0, f"/t{ARM}/stylus", POSE)
    point_key = rmw.data_keyexpr(0, f"/t{ARM}/points", POINT)
    ts = rmw.typestore()
    # the bridge connects to the daemon and listens for the ROS side, as on a bench PC
    ros_side = endpoint(free_port())
    with (
        session(listen=[ros_side], connect=[daemon.endpoint]) as sess,
        session(connect=[ros_side]) as ros,
    ):
        poses, points = Listener(ros, pose_key), Listener(ros, point_key)
        bridge = Ros2Bridge(sess, ARM, names)
        try:
            wait_for(lambda: len(points.samples) >= 2 and len(poses.samples) > 500, 15,
                     what="poses and two points")  # fmt: skip
        finally:
            gids = (bridge.stylus.gid, bridge.points.gid)
            bridge.close()
            poses.close()
            points.close()
    assert gids[0] == rmw.gid_of(bridge.stylus.token_keyexpr) != gids[1]
    by_t = {}
    for tip in daemon.recorder.tips:
        by_t.setdefault(tip["t_ns"], []).append(tip)
    seqs = []
    for payload, att in poses.samples:
        assert payload[:4] == b"\x00\x01\x00\x00"  # CDR, little-endian
        msg = ts.deserialize_cdr(payload, POSE)
        assert msg.header.frame_id == "arm_base"
        t_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        p, o = msg.pose.position, msg.pose.orientation
        q = (o.x, o.y, o.z, o.w)
        r = _matrix(q)
        # the very sample (stamp to the ns); packets read in one go can share a stamp
        tips = by_t.get(t_ns, [])
        same = [
            t
            for t in tips
            if np.allclose((p.x, p.y, p.z), np.array(t["tip_mm"]) / 1000, rtol=0, atol=1e-12)
            and np.allclose(r[:, 2], t["axis"] / np.linalg.norm(t["axis"]), rtol=0, atol=1e-9)
        ]
        assert same, f"pose at {t_ns} matches none of {tips}"
        assert sum(c * c for c in q) == pytest.approx(1.0, abs=1e-12)
        assert quaternion_xyzw(tuple(map(tuple, r))) == pytest.approx(q, abs=1e-9)
        assert att is not None and len(att) == 33
        seq, source_ns, n, gid = rmw.ATTACHMENT.unpack(att)
        assert n == 16 and gid == gids[0] and source_ns >= t_ns
        seqs.append(seq)
    # from 1, increasing, none repeated (and none lost unless Zenoh's queue overflowed,
    # as rmw_zenoh's own DROP publishers allow)
    assert seqs[0] == 1 and seqs == sorted(set(seqs)) and len(seqs) >= 0.99 * seqs[-1]
    published = {p["seq"]: p for p in daemon.recorder.points}
    for payload, att in points.samples:
        msg = ts.deserialize_cdr(payload, POINT)
        t_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        match = [p for p in published.values() if p["t_ns"] == t_ns]
        assert len(match) == 1
        np.testing.assert_allclose(
            (msg.point.x, msg.point.y, msg.point.z), np.array(match[0]["tip_mm"]) / 1000, atol=1e-12
        )
        assert rmw.ATTACHMENT.unpack(att)[3] == gids[1]


def test_the_command_declares_rmw_zenohs_tokens_and_keys(daemon):
    zid_re = r"[0-9a-f]{1,32}"
    ros_side = endpoint(free_port())
    child = idcmmd("ros2", "--arm", ARM, "--domain", "7", "--namespace", "lab/arm1",
                   "--frame-id", "cmm", "--connect", daemon.endpoint,
                   "--listen", ros_side)  # fmt: skip
    key = f"7/lab/arm1/stylus/geometry_msgs::msg::dds_::PoseStamped_/{POSE_HASH}"

    def tokens_now() -> list[str]:
        return [str(r.ok.key_expr) for r in ros.liveliness().get("@ros2_lv/7/**", timeout=2)
                if r.ok is not None]  # fmt: skip

    with session(connect=[ros_side]) as ros:
        try:
            poses = Listener(ros, key)
            wait_for(lambda: len(poses.samples) > 50, 20, what="poses on the documented key")
            tokens = wait_for(lambda: len(tokens_now()) == 3 and tokens_now(), 10,
                              what="three liveliness tokens")  # fmt: skip
            poses.close()
        finally:
            assert child.stop() == 0, child.stderr
    node = [t for t in tokens if "/NN/" in t]
    pubs = sorted(t for t in tokens if "/MP/" in t)
    assert len(node) == 1 and re.fullmatch(
        rf"@ros2_lv/7/({zid_re})/0/0/NN/%/%lab%arm1/idcmm_bridge", node[0]
    ), tokens
    zid = node[0].split("/")[2]
    assert pubs == [
        f"@ros2_lv/7/{zid}/0/1/MP/%/%lab%arm1/idcmm_bridge/%lab%arm1%stylus/"
        f"geometry_msgs::msg::dds_::PoseStamped_/{POSE_HASH}/::,10:,:,:,,",
        f"@ros2_lv/7/{zid}/0/2/MP/%/%lab%arm1/idcmm_bridge/%lab%arm1%points/"
        "geometry_msgs::msg::dds_::PointStamped_/"
        "RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897/::,10:,:,:,,",
    ]
    msg = rmw.typestore().deserialize_cdr(poses.samples[-1][0], POSE)
    assert msg.header.frame_id == "cmm"
    *_, gid = rmw.ATTACHMENT.unpack(poses.samples[-1][1])
    assert gid == rmw.gid_of(pubs[0])


def test_bad_names_are_refused_in_one_line():
    for args, text in (
        (("--namespace", "1lab"), "namespace '1lab'"),
        (("--node", "my-node"), "node name 'my-node'"),
        (("--domain", "300"), "domain 300"),
        (("--arm", "left-*"), "--arm 'left-*'"),
    ):
        child = idcmmd("ros2", *args)
        assert child.wait(20) == 2
        lines = child.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("idcmmd ros2: ") and text in lines[0]


def test_no_pose_while_the_arm_is_disconnected(daemon):
    key = rmw.data_keyexpr(0, f"/d{ARM}/stylus", POSE)
    with session(connect=[daemon.endpoint]) as sess:
        poses = Listener(sess, key)  # same session: local delivery
        bridge = Ros2Bridge(sess, ARM, Ros2Names(namespace=f"d{ARM}"))
        try:
            wait_for(lambda: len(poses.samples) > 100, 10, what="poses")
            daemon.emu.faults.unplug()
            wait_for(lambda: daemon.recorder.state() == "disconnected", 10, what="disconnected")
            wait_for(lambda: not bridge.feed.live, 5, what="the bridge to see it")
            time.sleep(0.1)
            n = len(poses.samples)
            time.sleep(1.0)
            assert len(poses.samples) == n
            daemon.emu.faults.replug()
            wait_for(lambda: len(poses.samples) > n + 100, 20, what="poses again")
        finally:
            bridge.close()
            poses.close()


def test_rate_thins_the_poses_by_their_stamps(daemon):
    key = rmw.data_keyexpr(0, f"/r{ARM}/stylus", POSE)
    with session(connect=[daemon.endpoint]) as sess:
        poses = Listener(sess, key)
        bridge = Ros2Bridge(sess, ARM, Ros2Names(namespace=f"r{ARM}"), rate_hz=50.0)
        try:
            wait_for(lambda: len(poses.samples) > 60, 10, what="poses")
        finally:
            bridge.close()
            poses.close()
    ts = rmw.typestore()
    stamps = []
    for payload, _ in poses.samples:
        h = ts.deserialize_cdr(payload, POSE).header.stamp
        stamps.append(h.sec * 1_000_000_000 + h.nanosec)
    gaps = np.diff(stamps)
    assert gaps.min() >= 20_000_000  # at most 50 a second, by the tips' own clock
    assert np.median(gaps) < 25_000_000  # and not much fewer (tips come every 1.4 ms)
