"""``idcmmd ros2``: republish one daemon's stylus as ROS 2 topics over rmw_zenoh."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from idcmm.daemon.config import DEFAULT_ENDPOINT, ConfigError, add_zenoh_arguments, open_session


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "ros2",
        help="publish the stylus as ROS 2 topics (rmw_zenoh, no ROS needed here)",
        description=(
            "Subscribe to a running daemon over Zenoh and publish, as a ROS 2 node seen by "
            "every rmw_zenoh system on the same Zenoh network, geometry_msgs/msg/PoseStamped "
            "on /NS/stylus and geometry_msgs/msg/PointStamped on /NS/points (metres). "
            f"Connects to {DEFAULT_ENDPOINT} by default; to reach ROS nodes through their "
            "router use --mode client --connect tcp/ROUTER:7447."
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
        type=float,
        default=0.0,
        metavar="HZ",
        help="at most HZ poses a second (default 0: every tip)",
    )
    p.add_argument("--seconds", type=float, metavar="S", help="stop after S seconds")
    add_zenoh_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from idcmm.daemon.bridges.feed import (
        bridge_zenoh_settings,
        check_arm_name,
        run_until_stopped,
    )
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
        if args.rate < 0:
            raise ValueError(f"--rate must not be negative, got {args.rate}")
        settings = bridge_zenoh_settings(args)
        session = open_session(settings)
    except (ValueError, ConfigError) as exc:
        print(f"idcmmd ros2: {exc}", file=sys.stderr)
        return 2
    bridge = None
    try:
        bridge = Ros2Bridge(session, args.arm, names, rate_hz=args.rate)
        print(
            f"ROS 2 node {names.namespace.rstrip('/')}/{names.node} (domain {names.domain}): "
            f"{bridge.stylus.topic}, {bridge.points.topic} for arm {args.arm} "
            f"({bridge.feed.why})",
            flush=True,
        )
        run_until_stopped(args.seconds)
        return 0
    finally:
        if bridge is not None:
            bridge.close()
        session.close()
