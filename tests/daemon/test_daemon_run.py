"""``idcmmd run`` end to end: a child process, the real driver on a pseudo-terminal, real Zenoh.

The emulator runs in this test process (so the test can pull its cable or cut
its power) behind a stable symlink, exactly like ``/dev/microscribe``; or the
daemon runs its own with ``--emulate``. Viewers are Zenoh sessions here.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from daemon_helpers import (
    Child,
    copy_calibration,
    endpoint,
    free_port,
    idcmmd,
    notify_listener,
    session,
    wait_for,
)

from idcmm.calibration.files import write_calibration
from idcmm.calibration.presets import load_preset
from idcmm.daemon.emulated import build_emulator
from idcmm.daemon.messages import PointMessage, StatusMessage, TipMessage
from idcmm.driver.emulator import DEFAULT_COUNTS_PER_REV, Emulator

#: Every daemon here gets a name of its own: the machine is shared, and a daemon of
#: another test run that happens onto the same network must not count as ours.
ARM = f"test{os.getpid()}"
LEFT, RIGHT = f"{ARM}-left", f"{ARM}-right"


class Viewer:
    """Records everything published under idcmm/** and liveliness tokens."""

    def __init__(self, sess) -> None:
        self.sess = sess
        self.tips: dict[str, list[dict]] = {}
        self.points: dict[str, list[dict]] = {}
        self.statuses: dict[str, list[dict]] = {}
        self.alive: list[tuple[str, str]] = []
        self._subs = [
            sess.declare_subscriber("idcmm/**", self._on),
            sess.liveliness().declare_subscriber(
                "idcmm/*/alive", lambda s: self.alive.append((str(s.key_expr), str(s.kind)))
            ),
        ]

    def _on(self, s) -> None:
        _, arm, leaf = str(s.key_expr).split("/")
        msg = json.loads(s.payload.to_bytes())
        if leaf == "tip":
            self.tips.setdefault(arm, []).append(msg)
        elif leaf == "point":
            self.points.setdefault(arm, []).append(msg)
        elif leaf == "status":
            self.statuses.setdefault(arm, []).append(msg)

    def last(self, arm: str = ARM) -> dict:
        st = self.statuses.get(arm)
        return st[-1] if st else {}

    def state(self, arm: str = ARM) -> str | None:
        return self.last(arm).get("state")

    def n(self, arm: str = ARM) -> int:
        return len(self.tips.get(arm, []))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def paper_emulator() -> Emulator:
    """What ``idcmmd emulate --preset paper`` serves: Table 1 in EEPROM, Table 2 joints."""
    return build_emulator("paper", seed=2, baudrate=115200)


@pytest.fixture
def notify_socket(tmp_path: Path):
    with notify_listener(tmp_path / "notify.sock", timeout=0.2) as sock:
        yield sock, str(tmp_path / "notify.sock")


def _datagrams(sock: socket.socket, until: float) -> list[bytes]:
    out = []
    while time.monotonic() < until:
        try:
            out.append(sock.recv(4096))
        except TimeoutError:
            continue
        if any(b"WATCHDOG=1" in d for d in out) and any(b"READY=1" in d for d in out):
            break
    return out


def test_emulate_publishes_notifies_and_stops_on_sigterm(notify_socket):
    sock, path = notify_socket
    port = free_port()
    with session(connect=[endpoint(port)]) as sess:
        viewer = Viewer(sess)
        env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000"}  # ping every 0.5 s
        child = idcmmd("run", "--emulate", "--arm", ARM, "--listen", endpoint(port), env=env)
        try:
            got = _datagrams(sock, time.monotonic() + 30)
            ready = [d for d in got if b"READY=1" in d]
            assert ready, f"no READY=1 in {got}:\n{child.stderr}"
            assert any(b"WATCHDOG=1" in d for d in got)
            # READY comes after the first publication: by then tips are flowing
            wait_for(lambda: viewer.n() > 300, what="tips")
            wait_for(lambda: (f"idcmm/{ARM}/alive", "SampleKind.PUT") in viewer.alive, what="token")
            cal = json.loads(
                next(iter(sess.get(f"idcmm/{ARM}/calibration", timeout=5))).ok.payload.to_bytes()
            )
            assert cal["format"] == "idcmm-calibration/1"
        finally:
            t0 = time.monotonic()
            rc = child.stop(timeout=5)
            took = time.monotonic() - t0
        assert rc == 0, child.stderr
        assert took < 2.0, f"SIGTERM took {took:.2f} s"
        wait_for(
            lambda: (f"idcmm/{ARM}/alive", "SampleKind.DELETE") in viewer.alive, what="undeclare"
        )
        tips = [TipMessage.model_validate(t) for t in viewer.tips[ARM]]
        true = load_preset("paper-true")
        assert {t.calibration for t in tips} == {true.digest()}
        # θ is a whole number of counts: recover it exactly from the 5-decimal field
        cpr = np.array(DEFAULT_COUNTS_PER_REV)
        theta = np.round(np.array([t.joint_deg for t in tips[-50:]]) * cpr / 360) * 360 / cpr
        want, _ = true.tip_and_axis(theta)
        np.testing.assert_allclose([t.tip_mm for t in tips[-50:]], want, atol=6e-5)
        seqs = [t.seq for t in tips]
        assert seqs == sorted(seqs) and all(t.t_device is not None for t in tips)
        # the wall clock of arrival is now-ish
        assert abs(tips[-1].t_ns / 1e9 - time.time()) < 5.0
        viewer.close()


def _start_daemon(port: int, link: str, *extra: str) -> Child:
    return idcmmd(
        "run",
        "--port",
        link,
        "--calibration",
        "preset:paper-true",
        "--listen",
        endpoint(port),
        *(extra or ("--arm", ARM)),
    )


def test_unplug_power_cycle_and_garbage_are_survived(tmp_path: Path):
    link = str(tmp_path / "microscribe")
    emu = paper_emulator()
    emu.serve_pty(link=link)
    port = free_port()
    child = None
    try:
        with session(connect=[endpoint(port)]) as sess:
            viewer = Viewer(sess)
            child = _start_daemon(port, link)
            wait_for(lambda: viewer.n() > 200, 30, what="tips")
            # cable pulled
            emu.faults.unplug()
            wait_for(lambda: viewer.state() == "disconnected", what="status disconnected")
            down = viewer.statuses[ARM][-1]
            assert down["last_error"] and down["device"] is None
            time.sleep(1.0)
            n = viewer.n()
            emu.faults.replug()
            wait_for(lambda: viewer.state() == "connected", 20, what="connected again")
            wait_for(lambda: viewer.n() > n + 200, what="tips after replug")
            # power cycle
            emu.faults.power_cycle()
            wait_for(lambda: viewer.state() == "disconnected", what="disconnected on power-cycle")
            n = viewer.n()
            wait_for(lambda: viewer.state() == "connected", 20, what="re-signed-on")
            wait_for(lambda: viewer.n() > n + 200, what="tips after power-cycle")
            st = StatusMessage.model_validate(viewer.statuses[ARM][-1])
            assert st.reconnects >= 2
            # garbage on the line costs packets, not the stream
            emu.faults.garbage(200)
            n = viewer.n()
            wait_for(lambda: viewer.n() > n + 300, what="tips after garbage")
            status = StatusMessage.model_validate_json(
                next(iter(sess.get(f"idcmm/{ARM}/status", timeout=5))).ok.payload.to_bytes()
            )
            assert status.state == "connected" and status.decode_errors > 0
            assert child.proc.poll() is None  # it never exited
            viewer.close()
    finally:
        if child is not None:
            assert child.stop() == 0, child.stderr
        emu.stop()


def test_sighup_reloads_and_a_bad_file_is_refused(tmp_path: Path):
    link = str(tmp_path / "microscribe")
    cal = copy_calibration(tmp_path)
    conf = tmp_path / "idcmmd.toml"
    conf.write_text(
        f'arm = "{ARM}"\nport = "{link}"\ncalibration = "{cal}"\nwatch_calibration = false\n'
    )
    emu = paper_emulator()
    emu.serve_pty(link=link)
    port = free_port()
    child = None
    nominal = load_preset("paper-nominal")
    try:
        with session(connect=[endpoint(port)]) as sess:
            viewer = Viewer(sess)
            child = idcmmd("run", "--config", str(conf), "--listen", endpoint(port))
            wait_for(lambda: viewer.n() > 100, 30, what="tips")
            cal.write_text("{ not json")
            os.kill(child.proc.pid, signal.SIGHUP)
            wait_for(
                lambda: (viewer.last().get("calibration") or {}).get("error"),
                what="the refusal",
            )
            n = viewer.n()
            wait_for(lambda: viewer.n() > n + 100, what="tips after the refusal")
            assert viewer.tips[ARM][-1]["calibration"] == load_preset("paper-true").digest()
            write_calibration(nominal, cal)
            os.kill(child.proc.pid, signal.SIGHUP)
            wait_for(
                lambda: viewer.tips[ARM][-1]["calibration"] == nominal.digest(),
                what="the new calibration",
            )
            viewer.close()
    finally:
        if child is not None:
            assert child.stop() == 0, child.stderr
        emu.stop()
    assert "calibration refused" in child.stderr


def _two_arms(tmp_path: Path):
    emus, links = [], []
    for name in ("left", "right"):
        link = str(tmp_path / f"microscribe-{name}")
        emu = paper_emulator()
        emu.serve_pty(link=link)
        emus.append(emu)
        links.append(link)
    return emus, links


def test_two_daemons_side_by_side_directly(tmp_path: Path):
    emus, links = _two_arms(tmp_path)
    ports = [free_port(), free_port()]
    children = []
    try:
        # the viewer connects to both daemons (peers); each daemon listens on its own port
        with session(connect=[endpoint(p) for p in ports]) as sess:
            viewer = Viewer(sess)
            for name, link, port in zip((LEFT, RIGHT), links, ports, strict=True):
                children.append(_start_daemon(port, link, "--arm", name))
            wait_for(lambda: viewer.n(LEFT) > 200 and viewer.n(RIGHT) > 200, 30, what="both")
            assert {LEFT, RIGHT} <= set(viewer.tips)
            viewer.close()
    finally:
        for c in children:
            assert c.stop() == 0, c.stderr
        for e in emus:
            e.stop()


@pytest.mark.slow
def test_two_daemons_through_idcmmd_router_and_watch(tmp_path: Path):
    emus, links = _two_arms(tmp_path)
    rport = free_port()
    behind = ("--mode", "client", "--connect", endpoint(rport))
    run_args = ("run", "--calibration", "preset:paper-true", *behind)
    children = []
    router = None
    try:
        # the daemons start first: a router that is not up yet is waited for, not fatal
        for name, link in zip((LEFT, RIGHT), links, strict=True):
            children.append(idcmmd(*run_args, "--port", link, "--arm", name))
        for c in children:
            c.wait_stderr("retrying in")
        router = idcmmd("router", "--listen", endpoint(rport))
        router.wait_stderr(endpoint(rport))
        with session(connect=[endpoint(rport)], mode="client") as sess:
            viewer = Viewer(sess)
            wait_for(lambda: viewer.n(LEFT) > 200 and viewer.n(RIGHT) > 200, 30, what="both")
            viewer.close()
        watch = idcmmd("watch", "--seconds", "2", "--arm", f"{ARM}-*", *behind)
        assert watch.wait(30) == 0, watch.stderr
        lines = watch.stdout.splitlines()
        assert any(ln.startswith(f"{LEFT} connected") and "Hz" in ln for ln in lines), lines
        assert any(ln.startswith(f"{RIGHT} connected") for ln in lines), lines
    finally:
        for c in children:
            assert c.stop() == 0, c.stderr
        if router is not None:
            assert router.stop() == 0, router.stderr
        for e in emus:
            e.stop()


@pytest.mark.slow
def test_watch_points_only():
    port = free_port()
    child = idcmmd("run", "--emulate", "--arm", ARM, "--listen", endpoint(port))
    watch = idcmmd(
        "watch", "--points", "--arm", ARM, "--seconds", "20", "--connect", endpoint(port)
    )
    try:
        with session(connect=[endpoint(port)]) as sess:
            viewer = Viewer(sess)
            # DemoArm pauses and presses the pedal every 6 s
            wait_for(lambda: viewer.points.get(ARM), 20, what="a point")
            p = PointMessage.model_validate(viewer.points[ARM][0])
            # the paper arm's 4096-count wrist encoders (0.088°) dominate the spread
            assert p.n >= 100 and max(p.std_mm) < 0.3
            # watch may have connected after the first point (Zenoh retries every 1-4 s)
            wait_for(lambda: "POINT #" in watch.stdout, 15, what="a point in watch's output")
            assert watch.stop() == 0, watch.stderr
            line = next(ln for ln in watch.stdout.splitlines() if "POINT #" in ln)
            seq = int(line.split("#")[1].split()[0])
            wait_for(lambda: len(viewer.points[ARM]) >= seq, what="the point at the viewer")
            p = PointMessage.model_validate(viewer.points[ARM][seq - 1])
            assert line.startswith(f"{ARM} POINT #{seq} right") and f"n={p.n}" in line
            assert f"{p.tip_mm[0]:9.3f}" in line
            viewer.close()
    finally:
        watch.stop()
        assert child.stop() == 0, child.stderr
