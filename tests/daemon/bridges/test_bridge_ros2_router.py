"""ROS 2 on the same machine: a real Zenoh router configured as ``rmw_zenohd`` is, on a free
loopback port standing for 7447.

rmw_zenohd (``rmw_zenoh_cpp/config/DEFAULT_RMW_ZENOH_ROUTER_CONFIG.json5``) is a router
with gossip on and failover brokering off, and a ROS node
(``DEFAULT_RMW_ZENOH_SESSION_CONFIG.json5``) is a peer that connects to it, listens on a
port of its own and gossips to it only. ``idcmmd router`` with those keys is that router;
a Zenoh session with the node's keys is the ROS node. The port is the parameter: the
commands get it with ``--connect``/``--listen`` exactly as they would take 7447 by
default (and :func:`ros2_zenoh_settings` takes the default endpoint as an argument).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from daemon_helpers import Child, endpoint, free_port, idcmmd, session, wait_for
from rosbags.typesys import Stores, get_typestore

from idcmm.daemon.cli import build_parser
from idcmm.daemon.commands.ros2 import ros2_zenoh_settings
from idcmm.daemon.zenoh_probe import Answer, probe, probe_address

ARM = f"ros{os.getpid()}"
POSE_HASH = "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
POSE_TYPE = "geometry_msgs::msg::dds_::PoseStamped_"
GOSSIP = {"router": ["router", "peer"], "peer": ["router"]}

#: The keys of rmw_zenohd's default file that decide who reaches whom.
RMW_ZENOHD = {
    "mode": "router",
    "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True, "target": GOSSIP}},
    "routing": {"router": {"peers_failover_brokering": False}},
    "timestamping": {"enabled": {"router": True, "peer": True, "client": True}},
}


def ros_node_config(router: str) -> zenoh.Config:
    """A ROS node's session as rmw_zenoh opens it (its own listener, gossip to the router)."""
    doc = {
        "mode": "peer",
        "connect": {"endpoints": [router]},
        "listen": {"endpoints": ["tcp/127.0.0.1:0"]},
        "scouting": {
            "multicast": {"enabled": False},
            "gossip": {
                "enabled": True,
                "target": GOSSIP,
                "autoconnect": {"router": [], "peer": ["router", "peer"]},
            },
        },
    }
    return zenoh.Config.from_json5(json.dumps(doc))


@pytest.fixture(scope="module")
def rmw_zenohd(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    conf = tmp_path_factory.mktemp("rmw") / "rmw_zenohd.json5"
    conf.write_text(json.dumps(RMW_ZENOHD))
    ep = endpoint(free_port())
    router = idcmmd("router", "--zenoh-config", str(conf), "--listen", ep)
    try:
        router.wait_stderr("zenoh router", 20)
        yield ep
    finally:
        assert router.stop() == 0, router.stderr


def _parse(*argv: str) -> object:
    return build_parser().parse_args(["ros2", *argv])


@contextlib.contextmanager
def _silent_tcp() -> Iterator[str]:
    """A TCP port that accepts and never speaks Zenoh."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    try:
        yield endpoint(srv.getsockname()[1])
    finally:
        srv.close()


def test_probe_tells_a_router_a_peer_and_nothing(rmw_zenohd: str):
    peer_ep = endpoint(free_port())
    with session(listen=[peer_ep]):
        assert probe(rmw_zenohd) is Answer.ROUTER
        assert probe(peer_ep) is Answer.PEER
    assert probe(endpoint(free_port())) is Answer.NOTHING
    with _silent_tcp() as ep:
        assert probe(ep, timeout_s=0.5) is Answer.NOTHING


def test_probe_address_of_listen_endpoints():
    assert probe_address("tcp/0.0.0.0:7447") == "tcp/127.0.0.1:7447"
    assert probe_address("tcp/[::]:7447") == "tcp/[::1]:7447"
    assert probe_address("tcp/127.0.0.1:7448#iface=lo") == "tcp/127.0.0.1:7448"
    assert probe_address("tls/127.0.0.1:7447") is None


def test_ros2_defaults_become_the_routers_client(rmw_zenohd: str):
    """No Zenoh flag: the default endpoint is probed; a router there makes a client of it."""
    settings, how = ros2_zenoh_settings(_parse(), default_connect=rmw_zenohd)
    assert (settings.mode, settings.connect, settings.listen) == ("client", [rmw_zenohd], [])
    assert how.startswith(f"client of the router on {rmw_zenohd}")


def test_ros2_defaults_stay_a_peer_of_a_daemon_and_say_so():
    peer_ep = endpoint(free_port())
    with session(listen=[peer_ep]):
        settings, how = ros2_zenoh_settings(_parse(), default_connect=peer_ep)
    assert (settings.mode, settings.connect, settings.listen) == ("peer", [peer_ep], [])
    assert "no Zenoh router answers there" in how


def test_ros2_flags_are_taken_as_given(rmw_zenohd: str):
    settings, how = ros2_zenoh_settings(_parse("--mode", "peer", "--connect", rmw_zenohd))
    assert settings.mode == "peer" and how == "peer as configured"


@pytest.mark.parametrize("holder", ["router", "peer"])
def test_run_names_who_holds_its_port(rmw_zenohd: str, holder: str):
    """``idcmmd run`` on a port rmw_zenohd holds: one line, exit 2, the router named and
    the two ways out; on a port another daemon holds, that instead."""
    with contextlib.ExitStack() as stack:
        ep = rmw_zenohd
        if holder == "peer":
            ep = endpoint(free_port())
            stack.enter_context(session(listen=[ep]))
        child = idcmmd("run", "--emulate", "--arm", ARM, "--listen", ep)
        assert child.wait(30) == 2, child.stderr
    lines = child.stderr.strip().splitlines()
    assert len(lines) == 1, child.stderr
    if holder == "router":
        assert f"a Zenoh router holds {ep}" in lines[0]
        assert f"--mode client --connect {ep}" in lines[0]
    else:
        assert f"a Zenoh peer holds {ep}" in lines[0] and "router" not in lines[0]


class Poses:
    """PoseStamped samples on one topic's data key, decoded with rosbags."""

    def __init__(self, sess: zenoh.Session, namespace: str) -> None:
        self.samples: list[tuple[object, bytes]] = []
        self._lock = threading.Lock()
        self._types = get_typestore(Stores.ROS2_JAZZY)
        key = f"0/{namespace}/stylus/{POSE_TYPE}/{POSE_HASH}"
        self._sub = sess.declare_subscriber(key, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        msg = self._types.deserialize_cdr(s.payload.to_bytes(), "geometry_msgs/msg/PoseStamped")
        att = s.attachment.to_bytes() if s.attachment is not None else b""
        with self._lock:
            self.samples.append((msg, att))

    def count(self) -> int:
        with self._lock:
            return len(self.samples)

    def close(self) -> None:
        self._sub.undeclare()


def _bridge(router: str, namespace: str, *flags: str) -> Child:
    return idcmmd("ros2", "--arm", ARM, "--namespace", namespace, "--connect", router, *flags)


def test_ros_node_sees_the_bridge_through_rmw_zenohd(rmw_zenohd: str, tmp_path: Path):
    """The documented setup: daemon a client of the router, ``idcmmd ros2`` with its
    defaults. A ROS node receives the poses and sees the node's token; a bridge forced
    to stay a peer (the old default) reaches no ROS node; ``idcmmd watch`` with its
    defaults sees the daemon through the router."""
    daemon = idcmmd("run", "--emulate", "--arm", ARM, "--mode", "client", "--connect", rmw_zenohd)
    auto = _bridge(rmw_zenohd, "auto")
    old = _bridge(rmw_zenohd, "old", "--mode", "peer")
    try:
        with contextlib.closing(zenoh.open(ros_node_config(rmw_zenohd))) as node:
            auto_poses, old_poses = Poses(node, "auto"), Poses(node, "old")
            wait_for(lambda: auto_poses.count() >= 50, 30, what="poses at the ROS node")
            wait_for(lambda: "client of the router" in "".join(auto.out), 5, what="banner")
            time.sleep(2.0)  # the old default had as long as the new one, and two seconds more
            tokens = [
                str(r.ok.key_expr)
                for r in node.liveliness().get("@ros2_lv/0/**", timeout=3)
                if r.ok is not None
            ]
            msg, att = auto_poses.samples[-1]
            assert msg.header.frame_id == "cmm_base" and len(att) == 33
            assert any(t.endswith("/NN/%/%auto/idcmm_bridge") for t in tokens), tokens
            assert old_poses.count() == 0
            auto_poses.close()
            old_poses.close()
        watch = idcmmd("watch", "--arm", ARM, "--seconds", "3", "--connect", rmw_zenohd)
        assert watch.wait(30) == 0, watch.stderr
        assert f"{ARM} connected" in watch.stdout, watch.stdout
    finally:
        for child in (auto, old, daemon):
            assert child.stop(10) == 0, child.stderr
