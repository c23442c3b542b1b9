"""``idcmmd capture`` as a child process against real Zenoh sessions and real files.

Most tests play the daemon's side themselves (a status queryable, point and
tip publishers on a loopback port), so each decides exactly which messages
arrive; one slow test captures from a real ``idcmmd run --emulate``.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from daemon_helpers import FakeDaemon, endpoint, free_port, idcmmd, session, wait_for

from idcmm.daemon.digitising.pointfiles import read_points

ARM = f"cap{os.getpid()}"
DIGEST = "0123456789abcdef"


def point_msg(seq: int, tip, axis, pedal: str = "right") -> dict:
    return {
        "seq": seq,
        "t_ns": 1_700_000_000_000_000_000 + seq,
        "pedal": pedal,
        "button": 0 if pedal == "right" else 1,
        "tip_mm": list(tip),
        "std_mm": [0.01, 0.02, 0.02],
        "axis": list(axis),
        "n": 50 + seq,
        "window_s": 0.25,
        "calibration": DIGEST,
    }


@pytest.fixture
def daemon():
    d = FakeDaemon(ARM, DIGEST)
    yield d
    d.close()


def capture(d: FakeDaemon, out: Path, *extra: str):
    return idcmmd("capture", "--arm", ARM, "--connect", endpoint(d.port), "--out", str(out), *extra)


RNG = np.random.default_rng(3)
TIPS = RNG.uniform(-200, 200, (4, 3))
AXES = RNG.normal(size=(4, 3))
AXES /= np.linalg.norm(AXES, axis=1, keepdims=True)


@pytest.mark.parametrize("ext", [".csv", ".ply", ".xyz", ".jsonl"])
def test_capture_round_trip_against_the_point_messages(daemon, tmp_path, ext):
    out = tmp_path / f"pts{ext}"
    child = capture(daemon, out, "--count", "3")
    daemon.wait_subscriber(daemon.point)
    msgs = [point_msg(i + 1, TIPS[i], AXES[i]) for i in range(4)]
    for m in msgs:
        daemon.point.put(json.dumps(m))
    assert child.wait(20) == 0, child.stderr
    back = read_points(out)
    np.testing.assert_allclose(back.xyz_mm, TIPS[:3], atol=6e-5)  # written with 4 decimals
    np.testing.assert_allclose(back.axes, AXES[:3], atol=6e-8)
    assert "3 points in" in child.stdout
    if ext == ".csv":
        lines = out.read_text().splitlines()
        header = next(line for line in lines if not line.startswith("#"))
        required = {"n", "t_ns", "pedal", "x_mm", "y_mm", "z_mm", "ax", "ay", "az", "std_mm"}
        assert required <= set(header.split(","))  # the minimum
        first = lines[lines.index(header) + 1].split(",")
        row = dict(zip(header.split(","), first, strict=True))
        assert (row["n"], row["t_ns"], row["pedal"]) == ("1", str(msgs[0]["t_ns"]), "right")
        assert float(row["std_mm"]) == pytest.approx(np.linalg.norm([0.01, 0.02, 0.02]), abs=1e-4)
        assert f"calibration {DIGEST}" in back.comments["idcmm capture"]
    if ext == ".ply":
        text = out.read_text()
        assert "element vertex 0000000003\n" in text and "property float nx" in text


JOINTS = [35.0, 50.0, 330.0, 30.0, 160.0]
COV = [[1e-4, 2e-5, 0.0], [2e-5, 4e-4, -1e-5], [0.0, -1e-5, 9e-4]]


@pytest.mark.parametrize("ext", [".csv", ".ply", ".xyz", ".jsonl"])
def test_every_format_keeps_the_joint_readings_and_the_uncertainty(daemon, tmp_path, ext):
    out = tmp_path / f"u{ext}"
    child = capture(daemon, out, "--count", "2")
    daemon.wait_subscriber(daemon.point)
    with_u = {**point_msg(1, TIPS[0], AXES[0]), "joint_deg": JOINTS, "cov_mm2": COV,
              "u_mm": [0.01, 0.02, 0.03]}  # fmt: skip
    bare = {**point_msg(2, TIPS[1], AXES[1]), "joint_deg": JOINTS, "u_note": "no uncertainty: x"}
    for m in (with_u, bare):
        daemon.point.put(json.dumps(m))
    assert child.wait(20) == 0, child.stderr
    text = out.read_text()
    if ext == ".csv":
        rows = [r for r in text.splitlines() if not r.startswith("#")]
        head = rows[0].split(",")
        assert head[-8:] == ["ux_mm", "uy_mm", "uz_mm", *(f"j{i}_deg" for i in range(1, 6))]
        first, second = (dict(zip(head, r.split(","), strict=True)) for r in rows[1:])
        assert [float(first[c]) for c in ("ux_mm", "uy_mm", "uz_mm")] == [0.01, 0.02, 0.03]
        assert [float(first[f"j{i}_deg"]) for i in range(1, 6)] == JOINTS
        assert second["ux_mm"] == "" and float(second["j3_deg"]) == 330.0
    elif ext == ".jsonl":
        first, second = (json.loads(r) for r in text.splitlines()[1:])
        assert first["joint_deg"] == JOINTS and first["cov_mm2"] == COV
        assert first["u_mm"] == [0.01, 0.02, 0.03] and "u_note" not in first
        assert second["u_note"] == "no uncertainty: x" and "u_mm" not in second
    elif ext == ".ply":
        assert "property double j1_deg\n" in text
        assert text.splitlines()[-1].split()[6:] == [f"{v:.5f}" for v in JOINTS]
    else:
        notes = [r for r in text.splitlines() if r.startswith("# joint_deg")]
        assert notes[0].split()[2:] == [*(f"{v:.5f}" for v in JOINTS), "u_mm", "0.010000",
                                         "0.020000", "0.030000"]  # fmt: skip
        assert "u_mm" not in notes[1]
    assert len(read_points(out).xyz_mm) == 2


def test_the_covariance_takes_the_ball_and_turns_with_the_frame(daemon, tmp_path):
    from idcmm.calibration.geometry import frame_3point
    from idcmm.calibration.uncertainty import BALL_FORM_MM
    from idcmm.daemon.digitising.framefile import frame_document, write_frame

    frame = frame_3point([[10, 20, 30.0]], [[50, 20, 30.0]], [[10, 60, 31.0]])
    frame_path = tmp_path / "part.json"
    write_frame(frame_path, frame_document(frame, "3-point", calibration=DIGEST, points={}))
    out = tmp_path / "ball.jsonl"
    child = capture(daemon, out, "--count", "1", "--ball-radius", "2", "--frame", str(frame_path))
    daemon.wait_subscriber(daemon.point)
    msg = {**point_msg(1, TIPS[0], AXES[0]), "joint_deg": JOINTS, "cov_mm2": COV,
           "u_mm": [0.01, 0.02, 0.03]}  # fmt: skip
    daemon.point.put(json.dumps(msg))
    assert child.wait(20) == 0, child.stderr
    doc = json.loads(out.read_text().splitlines()[1])
    r = frame.matrix[:3, :3]
    want = r @ (np.array(COV) + BALL_FORM_MM**2 * np.outer(AXES[0], AXES[0])) @ r.T
    np.testing.assert_allclose(doc["cov_mm2"], want, rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(doc["u_mm"], np.sqrt(np.diag(want)), atol=1e-6)


def test_ball_radius_and_frame_move_points_and_say_so(daemon, tmp_path):
    from idcmm.calibration.geometry import frame_3point
    from idcmm.daemon.digitising.framefile import frame_document, write_frame

    frame = frame_3point([[10, 20, 30.0]], [[50, 20, 30.0]], [[10, 60, 31.0]])
    frame_path = tmp_path / "part.json"
    write_frame(frame_path, frame_document(frame, "3-point", calibration=DIGEST, points={}))
    out = tmp_path / "ball.csv"
    child = capture(daemon, out, "--count", "2", "--ball-radius", "1.5", "--frame", str(frame_path))
    daemon.wait_subscriber(daemon.point)
    for i in range(2):
        daemon.point.put(json.dumps(point_msg(i + 1, TIPS[i], AXES[i])))
    assert child.wait(20) == 0, child.stderr
    back = read_points(out)
    # independently: the contact point is 1.5 mm on along the stylus, then R (p - o)
    r, o = frame.matrix[:3, :3], np.array([10, 20, 30.0])
    want = (TIPS[:2] + 1.5 * AXES[:2] - o) @ r.T
    np.testing.assert_allclose(back.xyz_mm, want, atol=6e-5)
    np.testing.assert_allclose(back.axes, AXES[:2] @ r.T, atol=6e-8)
    assert back.comments["ball_radius_mm"].startswith("1.5 ")
    assert str(frame_path) in back.comments["coordinates"]


def test_auto_mm_adds_a_point_every_d_mm_while_the_pedal_is_held(daemon, tmp_path):
    out = tmp_path / "scan.csv"
    child = capture(daemon, out, "--auto-mm", "2", "--count", "4")
    daemon.wait_subscriber(daemon.tip)

    def tip(x: float, buttons: int) -> str:
        return json.dumps({"seq": 1, "t_ns": 1, "t_device": None, "tip_mm": [x, 0.0, 0.0],
                           "axis": [0, 0, -1.0], "joint_deg": [0.0] * 5, "buttons": buttons,
                           "calibration": DIGEST})  # fmt: skip

    for x in (0.0, 5.0):  # pedal up: nothing
        daemon.tip.put(tip(x, 0))
    for x in np.arange(10.0, 17.01, 0.5):  # held from x = 10: points at 10, 12, 14, 16
        daemon.tip.put(tip(float(x), 1))
        time.sleep(0.005)
    assert child.wait(20) == 0, child.stderr
    back = read_points(out)
    np.testing.assert_allclose(back.xyz_mm[:, 0], [10, 12, 14, 16])
    assert "scan,right" in out.read_text()


def test_capture_says_when_the_arm_goes_away_and_comes_back(daemon, tmp_path):
    out = tmp_path / "gone.csv"
    child = capture(daemon, out, "--count", "1")
    daemon.wait_subscriber(daemon.status)
    gone = {"state": "disconnected", "last_error": "cannot open '/dev/ttyUSB0': no such port"}
    daemon.status.put(json.dumps(gone))
    daemon.status.put(json.dumps({"state": "connected"}))
    wait_for(lambda: "connected again" in child.stderr, 10, what="the reconnection said")
    daemon.wait_subscriber(daemon.point)
    daemon.point.put(json.dumps(point_msg(1, TIPS[0], AXES[0])))
    assert child.wait(20) == 0, child.stderr
    err = child.stderr
    assert "the arm is disconnected (cannot open '/dev/ttyUSB0': no such port)" in err
    assert err.index("disconnected") < err.index("connected again")
    assert len(read_points(out).xyz_mm) == 1


def test_ctrl_c_leaves_a_complete_file(daemon, tmp_path):
    out = tmp_path / "cut.ply"
    child = capture(daemon, out)
    daemon.wait_subscriber(daemon.point)
    for i in range(2):
        daemon.point.put(json.dumps(point_msg(i + 1, TIPS[i], AXES[i])))
    wait_for(lambda: "2 points" in child.stdout, 10, what="two points shown")
    child.proc.send_signal(signal.SIGINT)
    assert child.wait(10) == 0, child.stderr
    back = read_points(out)
    assert len(back.xyz_mm) == 2 and "element vertex 0000000002" in out.read_text()


def test_no_daemon_is_said_within_seconds_naming_the_endpoint(tmp_path):
    port = free_port()
    t0 = time.monotonic()
    child = idcmmd("capture", "--arm", ARM, "--connect", endpoint(port), "--out",
                   str(tmp_path / "x.csv"))  # fmt: skip
    assert child.wait(20) == 1
    assert time.monotonic() - t0 < 12
    assert endpoint(port) in child.stderr and "no daemon" in child.stderr
    assert "Traceback" not in child.stderr
    assert not (tmp_path / "x.csv").exists()


@pytest.mark.parametrize(
    "args, expect",
    [
        (["--out", "{tmp}/x.txt"], "unknown point format"),
        (["--out", "{tmp}/nofolder/x.csv"], "does not exist"),
        (["--out", "{tmp}/exists.csv"], "exists"),
        (["--out", "{tmp}/x.csv", "--frame", "{tmp}/exists.csv"], "exists.csv"),
        (["--out", "{tmp}/x.csv", "--arm", "left-*"], "one arm"),
        (["--out", "{tmp}/x.csv", "--auto-mm", "0"], "--auto-mm"),
    ],
)
def test_bad_arguments_are_one_line_before_anything_starts(tmp_path, args, expect):
    (tmp_path / "exists.csv").write_text("keep me\n")
    argv = [a.format(tmp=tmp_path) for a in args]
    child = idcmmd("capture", "--connect", endpoint(free_port()), *argv)
    assert child.wait(20) == 2
    err = child.stderr.strip()
    assert expect in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert (tmp_path / "exists.csv").read_text() == "keep me\n"


@pytest.mark.slow
def test_capture_from_a_real_daemon_on_the_emulator(tmp_path):
    # The emulator's demo arm pauses and presses the pedal every 6 s.
    port = free_port()
    run = idcmmd("run", "--emulate", "--arm", ARM, "--listen", endpoint(port))
    try:
        with session(connect=[endpoint(port)]) as viewer:
            got: list[dict] = []
            sub = viewer.declare_subscriber(
                f"idcmm/{ARM}/point", lambda s: got.append(json.loads(s.payload.to_bytes()))
            )
            out_csv, out_ply = tmp_path / "real.csv", tmp_path / "real.ply"
            args = ("--arm", ARM, "--connect", endpoint(port), "--count", "2")
            caps = [idcmmd("capture", *args, "--out", str(p)) for p in (out_csv, out_ply)]
            for c in caps:
                assert c.wait(40) == 0, c.stderr
            sub.undeclare()
    finally:
        run.stop(10)
    for out in (out_csv, out_ply):
        back = read_points(out)
        # the two points each capture wrote are two consecutive published point messages
        assert len(back.xyz_mm) == 2
        tips = np.array([m["tip_mm"] for m in got])
        for xyz, ax in zip(back.xyz_mm, back.axes, strict=True):
            m = got[int(np.argmin(np.linalg.norm(tips - xyz, axis=1)))]
            np.testing.assert_allclose(xyz, m["tip_mm"], atol=6e-5)
            np.testing.assert_allclose(ax, m["axis"], atol=6e-7)
