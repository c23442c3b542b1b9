"""``idcmmd ros2``: republish one daemon's stylus as ROS 2 topics over rmw_zenoh."""

from __future__ import annotations

import argparse
import os
from typing import TYPE_CHECKING

from idcmm.daemon.argtypes import rate_hz, seconds
from idcmm.daemon.config import DEFAULT_ENDPOINT, add_zenoh_arguments, open_zenoh, viewer_settings
from idcmm.daemon.errors import UsageError

if TYPE_CHECKING:
    from idcmm.daemon.commands import Subparsers
    from idcmm.daemon.config import ZenohSettings


def register(subparsers: Subparsers) -> None:
    p = subparsers.add_parser(
        "ros2",
        help="publish the stylus as ROS 2 topics (rmw_zenoh, no ROS needed here)",
        description=(
            "Subscribe to a running daemon over Zenoh and publish, as a ROS 2 node seen by "
            "every rmw_zenoh system on the same Zenoh network, geometry_msgs/msg/PoseStamped "
            "on /NS/stylus and geometry_msgs/msg/PointStamped on /NS/points (metres). "
            f"Connects to {DEFAULT_ENDPOINT} by default. Without --mode, --listen or "
            "--zenoh-config it asks what answers there: a Zenoh router (rmw_zenohd) makes the "
            "bridge its client, so that ROS nodes see it; a peer (idcmmd run) its peer."
        ),
    )
    p.add_argument("--arm", default="arm0", metavar="NAME", help="arm name (default arm0)")
    p.add_argument(
        "--domain",
        type=int,
        default=None,
        metavar="N",
        help="ROS domain id (default $ROS_DOMAIN_ID, else 0)",
    )
    p.add_argument(
        "--namespace", default="/idcmm", metavar="NS", help="topic namespace (default /idcmm)"
    )
    p.add_argument(
        "--node", default="idcmm_bridge", metavar="NAME", help="node name (default idcmm_bridge)"
    )
    p.add_argument(
        "--frame-id", default="cmm_base", metavar="ID", help="header frame_id (default cmm_base)"
    )
    p.add_argument(
        "--rate",
        type=rate_hz,
        default=0.0,
        metavar="HZ",
        help="at most HZ poses a second; 0: every tip (default 0)",
    )
    p.add_argument("--seconds", type=seconds, metavar="S", help="stop after S seconds")
    add_zenoh_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from idcmm.daemon.bridges.feed import check_arm_name, run_until_stopped
    from idcmm.daemon.bridges.ros2 import Ros2Bridge, Ros2Names

    try:
        check_arm_name(args.arm)
        domain = args.domain
        if domain is None:
            text = os.environ.get("ROS_DOMAIN_ID", "0") or "0"
            if not text.isdigit():
                raise ValueError(f"ROS_DOMAIN_ID {text!r}: expected a number")
            domain = int(text)
        names = Ros2Names(domain, args.namespace, args.node, args.frame_id)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    settings, how = ros2_zenoh_settings(args)
    session = open_zenoh(settings)
    bridge = None
    try:
        bridge = Ros2Bridge(session, args.arm, names, rate_hz=args.rate)
        print(
            f"ROS 2 node {names.namespace.rstrip('/')}/{names.node} (domain {names.domain}): "
            f"{bridge.stylus.topic}, {bridge.points.topic} for arm {args.arm} "
            f"({bridge.feed.why}); zenoh {how}",
            flush=True,
        )
        run_until_stopped(args.seconds)
        return 0
    finally:
        if bridge is not None:
            bridge.close()
        session.close()


def ros2_zenoh_settings(
    args: argparse.Namespace, default_connect: str = DEFAULT_ENDPOINT
) -> tuple[ZenohSettings, str]:
    """The bridge's Zenoh settings, and how they were chosen, in words.

    rmw_zenoh's nodes are peers that meet through their router with failover
    brokering off: a peer of the router is invisible to them, a client is not.
    Unless ``--mode``, ``--listen`` or ``--zenoh-config`` says otherwise, each
    connect endpoint (``default_connect`` when none is given) is probed: a router
    there makes the bridge its client; otherwise the bridge stays a peer that
    connects and does not listen, as every bridge is by default.
    """
    from idcmm.daemon.config import ZenohMode
    from idcmm.daemon.zenoh_probe import Answer, probe

    settings = viewer_settings(args, default_connect)
    if args.mode is not None or args.listen is not None or args.zenoh_config is not None:
        return settings, f"{settings.mode.value} as configured"
    routers = [ep for ep in settings.connect if probe(ep) is Answer.ROUTER]
    if routers:
        client = settings.model_copy(
            update={"mode": ZenohMode.CLIENT, "listen": [], "connect": routers}
        )
        return client, f"client of the router on {', '.join(routers)}: ROS 2 nodes on it see this"
    return settings, (
        f"peer of {', '.join(settings.connect)}: no Zenoh router answers there, so ROS 2 "
        "nodes behind rmw_zenohd do not see this (docs/bridges.md)"
    )
