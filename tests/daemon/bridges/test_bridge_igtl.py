"""``idcmmd igtl`` end to end: a real daemon on the emulator, the bridge on its own Zenoh
session, real OpenIGTLink clients over TCP on 127.0.0.1 (pyigtl's own client, and a
reader that decodes every message with pyigtl's classes)."""

from __future__ import annotations

import shutil
import socket
import struct
import subprocess
import time
from pathlib import Path

import numpy as np
import pyigtl
import pytest
from bridge_helpers import ARM, IgtlReader, running_daemon
from daemon_helpers import free_port, idcmmd, session, wait_for, wait_port

from idcmm.daemon.bridges.fanout import FanOutServer
from idcmm.daemon.bridges.igtl import IgtlBridge

TRANSFORM = "StylusTipToTracker"


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    with running_daemon(tmp_path_factory.mktemp("igtl")) as d:
        yield d


@pytest.fixture
def bridge(daemon):
    """An in-process bridge (its own Zenoh session) serving on a free port."""
    server = FanOutServer("127.0.0.1", free_port(), send_buffer_bytes=4096)
    server.start()
    with session(connect=[daemon.endpoint]) as sess:
        b = IgtlBridge(sess, ARM, server, rate_hz=60.0)
        try:
            yield b
        finally:
            b.close()
            server.close()
    assert server.exception is None


def test_transforms_are_the_published_tips_with_the_axis_as_z(daemon, bridge):
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", bridge.server.address[1])
    try:
        got = []
        deadline = time.monotonic() + 10
        while len(got) < 30 and time.monotonic() < deadline:
            msg = client.wait_for_message(TRANSFORM, timeout=1)
            if msg is not None:
                got.append(msg)
    finally:
        client.stop()
    assert len(got) >= 30
    for msg in got:
        m = np.asarray(msg.matrix, dtype=float)
        r = m[:3, :3]
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-6)
        assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-6)
        np.testing.assert_allclose(m[3], (0, 0, 0, 1))
        # the message timestamp is the tip's t_ns: the transform is one of those samples
        # (float32 on the wire: 0.001 mm, 2e-6 on the unit axis)
        tips = daemon.recorder.tips_at(round(msg.timestamp * 1e9))
        assert tips, f"no published tip at {msg.timestamp}"
        same = [t for t in tips if np.allclose(m[:3, 3], t["tip_mm"], rtol=0, atol=1e-3)
                and np.allclose(r[:, 2], t["axis"], rtol=0, atol=2e-6)]  # fmt: skip
        assert same, f"transform {m[:3, 3]}, {r[:, 2]} is none of {tips}"


def test_point_list_grows_with_each_pedal_point(daemon, bridge):
    reader = IgtlReader(bridge.server.address[1])
    try:
        wait_for(lambda: len(reader.of("STRING", "Pedal")) >= 3, 15, what="three presses")
        wait_for(lambda: len(reader.of("POINT", "Points")) >= 3, 5, what="three point lists")
    finally:
        reader.close()
    lists = reader.of("POINT", "Points")
    sizes = [len(p.positions) for p in lists]
    assert sizes == list(range(sizes[0], sizes[0] + len(sizes))), sizes
    published = {p["seq"]: p for p in daemon.recorder.points}
    last = lists[-1]
    for name, xyz in zip(last.names, last.positions, strict=True):
        p = published[int(name.removeprefix("P"))]
        np.testing.assert_allclose(xyz, p["tip_mm"], atol=1e-3)
    for s in reader.of("STRING", "Pedal"):
        seq, pedal, *xyz = s.string.split()
        assert pedal == published[int(seq)]["pedal"]
        np.testing.assert_allclose(
            [float(v) for v in xyz], published[int(seq)]["tip_mm"], atol=1e-4
        )
    # a client that connects later gets the whole list and the status at once
    late = IgtlReader(bridge.server.address[1])
    try:
        wait_for(lambda: late.of("POINT") and late.of("STRING", "Status"), 5, what="greeting")
        assert len(late.of("POINT")[0].positions) >= sizes[-1]
        assert late.of("STRING", "Status")[0].string == "connected"
    finally:
        late.close()


def test_two_clients_at_full_rate_while_a_third_stops_reading(bridge):
    port = bridge.server.address[1]
    stalled = IgtlReader(port, read=False, rcvbuf=2048)
    a, b = IgtlReader(port), IgtlReader(port)
    try:
        wait_for(lambda: bridge.server.client_count == 3, 5, what="three clients")
        time.sleep(1.0)  # the stalled client's socket buffers fill up
        sent0 = bridge.transforms_out
        time.sleep(3.0)
        sent = bridge.transforms_out - sent0
        # the stalled client holds at most the newest transform, not a backlog
        with bridge.server._lock:
            backlog = [c.backlog for c in bridge.server._clients.values()]
        assert max(backlog) < 1024, backlog
        assert bridge.server.client_count == 3
        bridge.close()  # no more transforms: what is in flight arrives

        def last(r: IgtlReader) -> float | None:
            got = r.of("TRANSFORM")
            return got[-1].timestamp if got else None

        wait_for(lambda: last(a) is not None and last(a) == last(b), 10,
                 what="the last transform at both")  # fmt: skip
        time.sleep(0.2)
        stamps = {
            name: [m.timestamp for m in r.of("TRANSFORM")] for name, r in (("a", a), ("b", b))
        }
    finally:
        for r in (stalled, a, b):
            r.close()
    # both reading clients got the same transforms, every one the bridge sent once both
    # were connected, while the third read nothing
    start = max(stamps["a"][0], stamps["b"][0])
    same_a = [t for t in stamps["a"] if t >= start]
    same_b = [t for t in stamps["b"] if t >= start]
    assert same_a == same_b and len(same_a) >= sent
    assert sent / 3.0 > 20, sent  # 60 Hz asked; a tick with no new tip is skipped


def test_fan_out_never_waits_for_a_stalled_client_and_drops_it_past_its_backlog():
    server = FanOutServer(
        "127.0.0.1", 0, max_backlog_bytes=256 * 1024, stall_s=0.5, send_buffer_bytes=4096
    )
    server.start()
    port = server.address[1]
    stalled = IgtlReader(port, read=False, rcvbuf=2048)
    reader = IgtlReader(port)
    vanished = socket.create_connection(("127.0.0.1", port))
    try:
        wait_for(lambda: server.client_count == 3, 5, what="three clients")
        # the vanished client resets its connection
        vanished.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        vanished.close()
        msgs = [pyigtl.StringMessage(f"{i:04d}" + "x" * 8000, device_name="S").pack()
                for i in range(200)]  # fmt: skip
        t0 = time.monotonic()
        for m in msgs:
            server.send(m)
        took = time.monotonic() - t0
        assert took < 0.5, f"send() waited: {took:.2f} s for 200 messages"
        wait_for(lambda: len(reader.of("STRING")) == 200, 10, what="all 200 at the reader")
        assert [s.string[:4] for s in reader.of("STRING")] == [f"{i:04d}" for i in range(200)]
        wait_for(lambda: server.client_count == 1, 5, what="stalled and vanished dropped")
        assert server.dropped_slow == 1
    finally:
        stalled.close()
        reader.close()
        server.close()
    assert server.exception is None


def test_disconnection_stops_transforms_and_status_says_why(daemon, bridge):
    reader = IgtlReader(bridge.server.address[1])
    try:
        wait_for(lambda: len(reader.of("TRANSFORM")) > 30, 5, what="transforms")
        daemon.emu.faults.unplug()
        wait_for(lambda: any("disconnected" in s.string for s in reader.of("STRING", "Status")),
                 10, what="a disconnected status")  # fmt: skip
        time.sleep(0.1)  # a transform already on the wire may still land
        t0 = time.monotonic()
        time.sleep(1.5)
        assert reader.count_since(t0) == 0
        daemon.emu.faults.replug()
        wait_for(lambda: reader.of("STRING", "Status")[-1].string == "connected", 20,
                 what="connected again")  # fmt: skip
        t1 = time.monotonic()
        wait_for(lambda: reader.count_since(t1) > 10, 10, what="transforms again")
    finally:
        reader.close()


def test_the_command_serves_and_refuses_bad_usage(daemon):
    port = free_port()
    child = idcmmd("igtl", "--arm", ARM, "--listen", f"127.0.0.1:{port}",
                   "--connect", daemon.endpoint, "--rate", "30",
                   "--transform-name", "ProbeToTracker")  # fmt: skip
    try:
        wait_port(port, 20)
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
        try:
            msg = client.wait_for_message("ProbeToTracker", timeout=10)
        finally:
            client.stop()
        assert msg is not None and daemon.recorder.tips_at(round(msg.timestamp * 1e9))
    finally:
        assert child.stop() == 0, child.stderr
    bad = idcmmd("igtl", "--listen", "localhost", "--connect", daemon.endpoint)
    assert bad.wait(20) == 2
    assert bad.stderr.strip().splitlines() == [
        "idcmmd igtl: --listen expects HOST:PORT, e.g. 127.0.0.1:18944, got 'localhost'"
    ]
    long = idcmmd("igtl", "--points-name", "x" * 21, "--connect", daemon.endpoint)
    assert long.wait(20) == 2 and "points name" in long.stderr


CXX_CLIENT = Path(__file__).with_name("interop") / "igtl_receive.cxx"
IGTL_HEADERS = Path("/usr/include/openigtlink/igtlClientSocket.h")


@pytest.fixture(scope="module")
def cxx_client(tmp_path_factory) -> Path:
    """The C++ reference library's client (Debian's libopenigtlink-dev), compiled here."""
    if not IGTL_HEADERS.exists() or shutil.which("g++") is None:
        pytest.skip(
            "needs g++ and the OpenIGTLink C++ library (apt-get install libopenigtlink-dev)"
        )
    exe = tmp_path_factory.mktemp("cxx") / "igtl_receive"
    subprocess.run(
        [
            "g++",
            "-O1",
            "-o",
            str(exe),
            str(CXX_CLIENT),
            f"-I{IGTL_HEADERS.parent}",
            "-lOpenIGTLink",
        ],
        check=True,
        capture_output=True,
    )
    return exe


def test_the_cxx_reference_library_reads_every_message(daemon, bridge, cxx_client):
    """What Slicer's OpenIGTLinkIF is built on decodes every message, CRC checked."""
    out = subprocess.run(
        [str(cxx_client), "127.0.0.1", str(bridge.server.address[1]), "200"],
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    ).stdout.splitlines()
    assert len(out) == 200 and not [ln for ln in out if ln.startswith(("CRCFAIL", "OTHER"))]
    assert out[0] == "STRING Status " + out[0].split()[2] + " " + out[0].split()[3] + " connected"
    transforms = [ln.split() for ln in out if ln.startswith("TRANSFORM StylusTipToTracker ")]
    assert len(transforms) > 150
    for f in transforms:
        t_ns = int(f[2]) * 1_000_000_000 + int(f[3])
        m = np.array([float(v) for v in f[4:]]).reshape(3, 4)
        tips = daemon.recorder.tips_at(t_ns)
        assert any(
            np.allclose(m[:, 3], t["tip_mm"], rtol=0, atol=1e-3)
            and np.allclose(m[:, 2], t["axis"], rtol=0, atol=2e-6)
            for t in tips
        ), f
    published = [p["tip_mm"] for p in daemon.recorder.points]
    for ln in out:
        if ln.startswith("POINT Points "):
            f = ln.split()
            xyz = np.array([float(v) for v in f[5:]]).reshape(int(f[4]), 3)
            # the bridge's points are the daemon's, in order, from the bridge's start on
            at = [
                next(j for j, q in enumerate(published) if np.allclose(p, q, rtol=0, atol=1e-3))
                for p in xyz
            ]
            assert at == list(range(at[0], at[0] + len(at))), at
