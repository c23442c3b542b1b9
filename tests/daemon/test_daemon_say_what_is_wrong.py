"""What the user is told when something is wrong: no daemon, a disconnected arm, Zenoh's
refusals, a listener open to a network; and ``watch --frame``'s part coordinates."""

from __future__ import annotations

import json
import os
import socket
import time

import numpy as np
import pytest
from daemon_helpers import FakeDaemon, copy_calibration, endpoint, free_port, idcmmd

from idcmm.daemon.config import (
    ZenohSettings,
    exposed_endpoints,
    exposure_warning,
    zenoh_message,
)

ARM = f"wrong{os.getpid()}"


def test_watch_with_no_daemon_says_so_naming_the_endpoint():
    port = free_port()
    watch = idcmmd("watch", "--arm", ARM, "--connect", endpoint(port), "--seconds", "5")
    assert watch.wait(30) == 0
    assert "no daemon answers" in watch.stderr and endpoint(port) in watch.stderr


def test_watch_shows_the_last_error_of_a_disconnected_arm(tmp_path):
    port = free_port()
    missing = tmp_path / "ttyUSB9"
    run = idcmmd("run", "--port", str(missing), "--arm", ARM, "--listen", endpoint(port),
                 "--calibration", "preset:paper-true")  # fmt: skip
    try:
        watch = idcmmd("watch", "--arm", ARM, "--connect", endpoint(port), "--seconds", "5")
        assert watch.wait(30) == 0, watch.stderr
    finally:
        run.stop(10)
    line = next(x for x in watch.stdout.splitlines() if x.startswith(ARM))
    assert "disconnected (" in line and "ttyUSB9" in line
    assert "no daemon answers" not in watch.stderr


def test_watch_frame_shows_part_coordinates(tmp_path):
    from idcmm.calibration.geometry import frame_3point
    from idcmm.daemon.digitising.framefile import frame_document, write_frame

    frame = frame_3point([[100, 0, 0.0]], [[100, 50, 0.0]], [[0, 0, 0.0]])  # X = base +Y
    path = tmp_path / "f.json"
    write_frame(path, frame_document(frame, "3-point", calibration=None, points={}))
    d = FakeDaemon(ARM, "feed")
    try:
        watch = idcmmd("watch", "--points", "--arm", ARM, "--connect", endpoint(d.port),
                       "--seconds", "4", "--frame", str(path))  # fmt: skip
        d.wait_subscriber(d.point)
        msg = {"seq": 1, "t_ns": 1, "pedal": "right", "button": 0, "tip_mm": [110.0, 20.0, 5.0],
               "std_mm": [0.01, 0.02, 0.02], "axis": [0, 0, -1], "n": 9, "window_s": 0.25,
               "calibration": "feed"}  # fmt: skip
        d.point.put(json.dumps(msg))
        assert watch.wait(30) == 0, watch.stderr
    finally:
        d.close()
    # base (110, 20, 5) is 10 mm from the origin along -Y_part (towards base +X) and
    # 20 mm along X_part: part (20, -10, 5)
    want = frame.apply([[110.0, 20.0, 5.0]])[0]
    np.testing.assert_allclose(want, [20.0, -10.0, 5.0], atol=1e-12)
    assert "(   20.000,   -10.000,     5.000) mm ± 0.030 n=9" in watch.stdout


def test_busy_port_is_one_line_with_a_hint_and_no_rust_paths():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        router = idcmmd("router", "--listen", endpoint(port))
        assert router.wait(30) == 2
    err = router.stderr.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert ".rs:" not in err and ".cargo" not in err
    assert "Address already in use" in err and "--listen another port" in err


def test_zenoh_message_strips_source_paths_and_adds_the_hint():
    raw = (
        "Unable to connect to any of [Single(tcp/127.0.0.1:1)]!  at /root/.cargo/git/checkouts/"
        "zenoh-1/cc83980/zenoh/src/net/runtime/orchestrator.rs:447."
    )
    text = zenoh_message(RuntimeError(raw))
    assert ".rs" not in text and "orchestrator" not in text
    assert text.startswith("Unable to connect to any of Single(tcp/127.0.0.1:1)")
    assert "is idcmmd run (or the router) running?" in text


def test_listening_off_the_loopback_is_said_out_loud():
    # (the tests bind the loopback only, so the words are checked, not a real 0.0.0.0)
    exposed = ZenohSettings(listen=["tcp/127.0.0.1:1", "tcp/0.0.0.0:2", "tcp/[::1]:3",
                                    "tcp/192.168.1.5:4", "tcp/localhost:5"])  # fmt: skip
    assert exposed_endpoints(exposed) == ["tcp/0.0.0.0:2", "tcp/192.168.1.5:4"]
    text = exposure_warning(exposed)
    assert text and "tcp/0.0.0.0:2, tcp/192.168.1.5:4" in text and "open to that network" in text
    assert exposure_warning(ZenohSettings(listen=["tcp/127.0.0.1:7447"])) is None
    assert (
        exposure_warning(ZenohSettings(mode="client", listen=[], connect=["tcp/10.0.0.1:1"]))
        is None
    )


@pytest.mark.parametrize("command", ["watch", "igtl", "ros2"])
def test_no_router_in_client_mode_is_a_failure_not_a_configuration_error(command):
    # issue 19, item 12: was exit 2 (ZenohUnreachable was a ConfigError)
    port = free_port()
    child = idcmmd(command, "--mode", "client", "--connect", endpoint(port), "--seconds", "1")
    assert child.wait(30) == 1, child.stderr
    err = child.stderr.strip().splitlines()
    assert len(err) == 1 and "nothing answers there" in err[0] and endpoint(port) in err[0], err


def point_msg(seq: int) -> dict:
    return {"seq": seq, "t_ns": seq, "pedal": "right", "button": 0, "tip_mm": [1.0, 2.0, 3.0],
            "std_mm": [0.01, 0.01, 0.01], "axis": [0, 0, -1.0], "n": 9, "window_s": 0.25,
            "calibration": "feed"}  # fmt: skip


def test_watch_points_does_not_say_no_daemon_while_points_arrive():
    # issue 19, item 6: "no daemon answers" came after 3 s whatever arrived
    d = FakeDaemon(ARM, "feed")
    try:
        watch = idcmmd("watch", "--points", "--arm", ARM, "--connect", endpoint(d.port),
                       "--seconds", "5")  # fmt: skip
        d.wait_subscriber(d.point)
        for i in range(8):
            d.point.put(json.dumps(point_msg(i + 1)))
            time.sleep(0.5)
        assert watch.wait(30) == 0, watch.stderr
    finally:
        d.close()
    assert "POINT #1" in watch.stdout
    assert "no daemon answers" not in watch.stderr


def test_watch_says_a_refused_reload_and_an_uncalibrated_daemon_plainly(tmp_path):
    # issue 19, item 9: both were invisible in watch
    port, raw_port = free_port(), free_port()
    cal = copy_calibration(tmp_path)
    run = idcmmd("run", "--emulate", "--arm", ARM, "--listen", endpoint(port), "--calibration",
                 str(cal))  # fmt: skip
    raw = idcmmd("run", "--emulate", "--arm", f"{ARM}-raw", "--listen", endpoint(raw_port),
                 "--calibration", "arm")  # fmt: skip
    try:
        run.wait_stderr("publishing")
        raw.wait_stderr("publishing")
        cal.write_text("{ not a calibration")  # the daemon refuses the reload, keeps the old
        run.wait_stderr("calibration refused")
        watch = idcmmd("watch", "--connect", endpoint(port), "--connect", endpoint(raw_port),
                       "--seconds", "4", "--arm", f"{ARM}*")  # fmt: skip
        assert watch.wait(30) == 0, watch.stderr
    finally:
        assert raw.stop() == 0, raw.stderr
        assert run.stop() == 0, run.stderr
    err = watch.stderr
    assert f"{ARM}: a calibration reload was refused" in err and str(cal) in err, err
    assert f"{ARM}-raw: measuring UNCALIBRATED" in err, err
    assert err.count("reload was refused") == 1  # said once, not every refresh
    lines = [ln for ln in watch.stdout.splitlines() if " tip " in ln]  # not the POINT lines
    assert "UNCALIBRATED" in next(ln for ln in lines if ln.startswith(f"{ARM}-raw "))
    assert "(reload refused)" in next(ln for ln in lines if ln.startswith(f"{ARM} "))
