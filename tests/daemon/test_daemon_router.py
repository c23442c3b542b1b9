"""``idcmmd router``: clients behind it reach each other; it stops cleanly on SIGTERM."""

from __future__ import annotations

import time

import zenoh
from daemon_helpers import endpoint, free_port, idcmmd, session, wait_for


def test_router_forwards_between_clients_and_stops_on_sigterm():
    port = free_port()
    proc = idcmmd("router", "--listen", endpoint(port))
    try:
        proc.wait_stderr(endpoint(port))
        got: list[bytes] = []
        with (
            session(connect=[endpoint(port)], mode="client") as a,
            session(connect=[endpoint(port)], mode="client") as b,
        ):
            warmed_up: list[bytes] = []

            def on_sample(s) -> None:
                into = warmed_up if str(s.key_expr).endswith("warm-up") else got
                into.append(s.payload.to_bytes())

            sub = b.declare_subscriber("idcmm/test/**", on_sample)
            # BLOCK: the default DROP may lose samples on a loaded machine.
            pub = a.declare_publisher(
                "idcmm/test/x", congestion_control=zenoh.CongestionControl.BLOCK
            )
            wait_for(lambda: pub.matching_status, what="the subscriber to be seen via the router")
            # Matching can be reported before the route carries samples: one sample through
            # first (put again until it arrives), then the ten that are checked.
            warm = a.declare_publisher("idcmm/test/warm-up")

            def warmed() -> bool:
                warm.put(b"w")
                time.sleep(0.05)
                return bool(warmed_up)

            wait_for(warmed, what="a first sample through the router")
            for i in range(10):
                pub.put(b"%d" % i)
            wait_for(lambda: len(got) == 10, what="ten samples through the router")
            assert got == [b"%d" % i for i in range(10)]
            sub.undeclare()
    finally:
        t0 = time.monotonic()
        rc = proc.stop()
    assert rc == 0, proc.stderr
    assert time.monotonic() - t0 < 2.0


def test_router_refuses_a_bad_endpoint():
    proc = idcmmd("router", "--listen", "tcp/not-an-address")
    assert proc.wait() == 2
    assert "idcmmd router:" in proc.stderr and "Traceback" not in proc.stderr
