"""When a bridge passes tips on, and what its Status says: a Zenoh session on 127.0.0.1
plays the daemon (its token, status and tips, written by hand), the OpenIGTLink bridge
runs on another session, a reader decodes what a client gets."""

from __future__ import annotations

import json
import os
import time

import pytest
from bridge_helpers import IgtlReader
from daemon_helpers import endpoint, free_port, session, wait_for

from idcmm.daemon.bridges.fanout import FanOutServer
from idcmm.daemon.bridges.feed import describe_status, parse_point, parse_tip
from idcmm.daemon.bridges.igtl import IgtlBridge, IgtlNames

ARM = f"feed{os.getpid()}"


def _tip(seq: int) -> bytes:
    return json.dumps(
        {"seq": seq, "t_ns": time.time_ns(), "t_device": None, "tip_mm": [1.0, 2.0, 3.0 + seq],
         "axis": [0.0, 0.0, -1.0], "joint_deg": [0, 0, 0, 0, 0], "buttons": 0,
         "calibration": "x"}
    ).encode()  # fmt: skip


def _status(state: str, error: str | None = None) -> bytes:
    return json.dumps({"arm": ARM, "state": state, "last_error": error}).encode()


def test_the_state_follows_the_daemons_token_and_status():
    port = free_port()
    with session(listen=[endpoint(port)]) as fake, session(connect=[endpoint(port)]) as sess:
        server = FanOutServer("127.0.0.1", 0)
        server.start()
        bridge = IgtlBridge(sess, ARM, server, rate_hz=100.0, names=IgtlNames(status="State"))
        reader = IgtlReader(server.address[1])
        tips = fake.declare_publisher(f"idcmm/{ARM}/tip")
        status = fake.declare_publisher(f"idcmm/{ARM}/status")
        seq = 0

        def stream(seconds: float) -> None:
            nonlocal seq
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                seq += 1
                tips.put(_tip(seq))
                time.sleep(0.005)

        def last_state() -> str | None:
            got = reader.of("STRING", "State")
            return got[-1].string if got else None

        try:
            wait_for(lambda: last_state() == f"waiting for the daemon of arm {ARM!r}", 5,
                     what="waiting")  # fmt: skip
            stream(0.5)  # tips without a daemon token or status: not passed on
            assert not reader.of("TRANSFORM")
            token = fake.liveliness().declare_token(f"idcmm/{ARM}/alive")
            wait_for(lambda: last_state() == "connected", 5, what="connected")
            stream(0.5)
            wait_for(lambda: len(reader.of("TRANSFORM")) > 10, 5, what="transforms")
            status.put(_status("disconnected", "serial read failed"))
            wait_for(lambda: last_state() == "arm disconnected: serial read failed", 5,
                     what="disconnected")  # fmt: skip
            n = len(reader.of("TRANSFORM"))
            stream(0.5)
            assert len(reader.of("TRANSFORM")) == n
            status.put(_status("connected"))
            wait_for(lambda: last_state() == "connected", 5, what="connected again")
            stream(0.5)
            wait_for(lambda: len(reader.of("TRANSFORM")) > n + 10, 5, what="transforms again")
            token.undeclare()
            wait_for(lambda: last_state() == f"daemon of arm {ARM!r} is gone", 5, what="gone")
            n = len(reader.of("TRANSFORM"))
            stream(0.5)
            assert len(reader.of("TRANSFORM")) == n
            # the newest tip only, never the same one twice
            stamps = [m.timestamp for m in reader.of("TRANSFORM")]
            assert len(set(stamps)) == len(stamps)
        finally:
            reader.close()
            bridge.close()
            server.close()


def test_describe_status_and_parsers():
    assert describe_status({"state": "connected", "last_error": "old"}) == (True, "connected")
    assert describe_status({"state": "signing-on", "last_error": None}) == (
        False, "arm signing-on"
    )  # fmt: skip
    tip = parse_tip(_tip(4))
    assert tip.seq == 4 and tip.tip_mm == (1.0, 2.0, 7.0) and tip.axis == (0.0, 0.0, -1.0)
    p = parse_point(b'{"seq": 2, "t_ns": 5, "pedal": "left", "tip_mm": [1, 2, 3], "n": 9}')
    assert (p.seq, p.pedal, p.tip_mm, p.n) == (2, "left", (1.0, 2.0, 3.0), 9)
    with pytest.raises(KeyError):
        parse_tip(b'{"seq": 1}')
