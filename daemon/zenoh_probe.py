"""What answers on a Zenoh endpoint: a router, a peer, or nothing.

ROS 2 over rmw_zenoh runs its router, ``rmw_zenohd``, on ``tcp/[::]:7447``: the
daemon's default port. Its nodes are peers that meet through it, and it forwards
nothing between peers that are not connected to each other (failover brokering
off), so a non-ROS session reaches ROS nodes only as the router's *client*.
Two commands need to know what holds an endpoint: ``idcmmd ros2`` becomes the
client of a router it finds, and ``idcmmd run`` says who holds the port it
cannot listen on. One short client session (multicast scouting off, loopback as
given) tells which: a client connected to a router lists it among
``routers_zid()``, one connected to a peer among ``peers_zid()``.
"""

from __future__ import annotations

import enum
import json
from collections.abc import Sequence


class Answer(enum.Enum):
    ROUTER = "router"
    PEER = "peer"
    NOTHING = "nothing"


#: Listen hosts that mean "every address": probed on the loopback.
_ANY_HOST = {"0.0.0.0": "127.0.0.1", "[::]": "[::1]"}


def probe(endpoint: str, timeout_s: float = 1.0) -> Answer:
    """Which kind of Zenoh node answers on ``endpoint`` (a ``tcp/HOST:PORT``).

    A port held by something that is not Zenoh is ``NOTHING`` after at most
    ``timeout_s`` (the handshake's open timeout); a free port at once.
    """
    import zenoh

    doc = {
        "mode": "client",
        "connect": {"endpoints": [endpoint], "timeout_ms": 0},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"unicast": {"open_timeout": max(1, int(timeout_s * 1000))}},
    }
    try:
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(doc)))
    except zenoh.ZError:
        return Answer.NOTHING
    try:
        if list(session.info.routers_zid()):
            return Answer.ROUTER
        return Answer.PEER if list(session.info.peers_zid()) else Answer.NOTHING
    finally:
        session.close()


def probe_address(listen: str) -> str | None:
    """The endpoint to probe for a listen endpoint (its own address, or the loopback for
    0.0.0.0 and [::]); None for what a plain client cannot open (tls/, quic/, udp/)."""
    proto, _, address = listen.partition("/")
    if proto != "tcp" or ":" not in address:
        return None
    host, _, port = address.split("#")[0].rpartition(":")
    return f"tcp/{_ANY_HOST.get(host, host)}:{port}"


def who_holds(listen: Sequence[str]) -> str | None:
    """For a listen that failed with "address in use": which Zenoh node holds the port and
    what to do instead, or None when no Zenoh node answers there."""
    for ep in listen:
        target = probe_address(ep)
        answer = probe(target) if target else Answer.NOTHING
        if answer is Answer.ROUTER:
            return (
                f"a Zenoh router holds {ep} (ROS 2's rmw_zenohd listens on 7447): make this "
                f"its client with --mode client --connect {target}, or --listen another port "
                "(docs/bridges.md, ROS 2 on the same machine)"
            )
        if answer is Answer.PEER:
            return (
                f"a Zenoh peer holds {ep} (another idcmmd run?): --listen another port, or "
                "give this arm its own name with --arm and its own port"
            )
    return None


__all__ = ["Answer", "probe", "probe_address", "who_holds"]
