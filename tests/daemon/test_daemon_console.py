"""A closed stdout is the end of the output (issue 19, item 3): for every command.

Each command runs as a child whose stdout is a pipe with no reader (its read
end closed before the child starts), the way ``| head -1`` leaves it after one
line: the command must still write its files, exit as it would have, and
print no traceback.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from daemon_helpers import FakeDaemon, endpoint

from idcmm.calibration.files import read_calibration
from idcmm.daemon.console import GuardedStream
from idcmm.daemon.digitising.framefile import read_frame
from idcmm.daemon.digitising.pointfiles import read_points

ARM = f"pipe{os.getpid()}"


def closed_stdout_run(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    """``idcmmd ARGS`` with stdout a pipe nobody reads (EPIPE at the first write)."""
    r, w = os.pipe()
    os.close(r)
    try:
        return subprocess.run(
            [sys.executable, "-m", "idcmm.daemon", *args],
            stdout=w,
            stderr=subprocess.PIPE,
            text=True,
            timeout=timeout,
        )
    finally:
        os.close(w)


def no_traceback(proc: subprocess.CompletedProcess[str]) -> None:
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr, proc.stderr
    assert "Exception ignored" not in proc.stderr, proc.stderr


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("sim")
    proc = closed_stdout_run(
        "calibrate", "simulate", "--out", str(folder), "--locations", "12", "--validation", "4",
        "--places", "0", "--held-out-places", "0",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    no_traceback(proc)
    return folder


def test_simulate_writes_its_files_with_stdout_closed(simulated: Path) -> None:
    for name in ("nominal.json", "truth.json", "train.jsonl", "validate.jsonl"):
        assert (simulated / name).stat().st_size > 0


def test_solve_writes_the_calibration_with_stdout_closed(simulated: Path, tmp_path: Path) -> None:
    out = tmp_path / "cal.json"
    proc = closed_stdout_run(
        "calibrate", "solve", str(simulated / "train.jsonl"), "--nominal",
        str(simulated / "nominal.json"), "--out", str(out), "--method", "lm",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    no_traceback(proc)
    assert read_calibration(out).digest() != read_calibration(simulated / "nominal.json").digest()


def test_fit_and_frame_define_with_stdout_closed(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    d = rng.normal(size=(20, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = tmp_path / "sphere.csv"
    pts.write_text("x_mm,y_mm,z_mm\n" + "".join(f"{x},{y},{z}\n" for x, y, z in 12.7 * d))
    proc = closed_stdout_run("fit", "sphere", str(pts))
    assert proc.returncode == 0, proc.stderr
    no_traceback(proc)
    for name, xyz in (("o", (0, 0, 0)), ("x", (50, 0, 0)), ("xy", (10, 40, 0))):
        (tmp_path / f"{name}.xyz").write_text(" ".join(map(str, xyz)) + "\n")
    out = tmp_path / "frame.json"
    proc = closed_stdout_run(
        "frame", "define", "--method", "3-point", "--origin", str(tmp_path / "o.xyz"),
        "--x", str(tmp_path / "x.xyz"), "--xy", str(tmp_path / "xy.xyz"), "--out", str(out),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    no_traceback(proc)
    frame, _ = read_frame(out)
    np.testing.assert_allclose(frame.apply([[50.0, 0.0, 0.0]])[0], [50.0, 0.0, 0.0], atol=1e-9)


def point_msg(seq: int) -> dict:
    return {"seq": seq, "t_ns": seq, "pedal": "right", "button": 0, "tip_mm": [seq, 2.0, 3.0],
            "std_mm": [0.01, 0.01, 0.01], "axis": [0.0, 0.0, -1.0], "n": 9, "window_s": 0.25,
            "calibration": "feed"}  # fmt: skip


def test_watch_ends_quietly_when_stdout_closes() -> None:
    d = FakeDaemon(ARM, "feed")
    try:
        t0 = time.monotonic()
        proc = closed_stdout_run("watch", "--arm", ARM, "--connect", endpoint(d.port), timeout=30)
    finally:
        d.close()
    assert proc.returncode == 0, proc.stderr
    no_traceback(proc)
    assert time.monotonic() - t0 < 15  # it ended by itself, with no --seconds


def test_capture_keeps_every_point_shown_when_stdout_closes(tmp_path: Path) -> None:
    d = FakeDaemon(ARM, "feed")
    out = tmp_path / "pts.csv"
    r, w = os.pipe()
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "idcmm.daemon", "capture", "--arm", ARM, "--connect",
             endpoint(d.port), "--out", str(out)],
            stdout=w, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        os.close(w)
        reader = os.fdopen(r, "r")
        assert reader.readline().startswith("capturing points of")
        reader.close()  # as `| head -1` does after its line
        d.wait_subscriber(d.point)
        d.point.put(json.dumps(point_msg(1)))
        _, err = proc.communicate(timeout=30)
    finally:
        d.close()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "failed" not in err, err
    assert "1 points in" in err
    np.testing.assert_allclose(read_points(out).xyz_mm, [[1.0, 2.0, 3.0]])


def test_info_writes_the_nominal_before_printing(tmp_path: Path) -> None:
    from driver_helpers import ControlledSource

    from idcmm.driver.emulator import Emulator

    emu = Emulator(ControlledSource())
    try:
        path = emu.serve_pty()
        out = tmp_path / "nominal.json"
        proc = closed_stdout_run("info", "--port", path, "--nominal-out", str(out))
    finally:
        emu.stop()
    assert proc.returncode == 0, proc.stderr
    no_traceback(proc)
    assert read_calibration(out).arm["serial"] == "40937"


def test_a_guarded_stream_raises_other_errors() -> None:
    class Full:
        def write(self, text: str) -> int:
            raise OSError(28, "No space left on device")

        def flush(self) -> None:
            pass

    with pytest.raises(OSError, match="No space"):
        GuardedStream(Full()).write("x")  # type: ignore[arg-type]
