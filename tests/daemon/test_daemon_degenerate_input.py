"""Degenerate input refused at the command line (issue 19, item 4): one line, no result.

Every case is a value a user can type or a file a user can hand over: a
non-finite or negative distance, a ball larger than the feature it touched,
frame points too close to fix a direction, a session reading of 1e308. Each is
refused with one line on stderr naming the flag or the file, and no output or
warning from inside numpy.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.simulation.experiment import simulate_preset
from idcmm.daemon.cli import main


def one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err and "Warning" not in err and "site-packages" not in err, err
    return lines[0]


def write_csv(path: Path, points) -> Path:
    path.write_text("x_mm,y_mm,z_mm\n" + "".join(f"{x},{y},{z}\n" for x, y, z in points))
    return path


@pytest.mark.parametrize(
    ("argv", "flag"),
    [(["capture", "--out", "c.csv", "--ball-radius", "nan"], "--ball-radius"),
     (["capture", "--out", "c.csv", "--auto-mm", "inf"], "--auto-mm"),
     (["capture", "--out", "c.csv", "--auto-mm", "0"], "--auto-mm"),
     (["fit", "sphere", "p.csv", "--ball-radius", "-1"], "--ball-radius"),
     (["fit", "sphere", "p.csv", "--ball-radius", "inf"], "--ball-radius")],
)  # fmt: skip
def test_a_non_finite_or_impossible_distance_is_a_usage_error(argv, flag, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    line = one_line(capsys.readouterr().err)
    assert flag in line and "finite" in line, line


def test_fit_refuses_a_ball_larger_than_the_sphere(tmp_path, capsys):
    rng = np.random.default_rng(1)
    d = rng.normal(size=(30, 3))
    d[:, 2] = np.abs(d[:, 2])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = write_csv(tmp_path / "s.csv", 12.7 * d)
    assert main(["fit", "sphere", str(pts), "--ball-radius", "20"]) == 2
    captured = capsys.readouterr()
    line = one_line(captured.err)
    assert "s.csv" in line and "larger than the feature" in line and captured.out == ""
    assert main(["fit", "sphere", str(pts), "--ball-radius", "2"]) == 0
    assert "10.7000" in capsys.readouterr().out  # the surface: 12.7 − 2 mm


def test_frame_define_refuses_an_x_point_a_micrometre_from_the_origin(tmp_path, capsys):
    o = write_csv(tmp_path / "o.csv", [(0, 0, 0)])
    x = write_csv(tmp_path / "x.csv", [(0.001, 0, 0)])
    xy = write_csv(tmp_path / "xy.csv", [(0, 20, 0)])
    out = tmp_path / "f.json"
    rc = main(["frame", "define", "--method", "3-point", "--origin", str(o), "--x", str(x),
               "--xy", str(xy), "--out", str(out)])  # fmt: skip
    assert rc == 1 and not out.exists()
    line = one_line(capsys.readouterr().err)
    assert "0.001 mm from the origin" in line and "at least 5 mm" in line


def test_a_session_reading_of_1e308_is_refused_naming_the_file_and_line(tmp_path):
    sim = simulate_preset(tmp_path / "sim", seed=1, locations=12, validation=2)
    lines = sim["train"].read_text().splitlines()
    doc = json.loads(lines[3])
    doc["joint_deg"][2] = 1e308
    lines[3] = json.dumps(doc)
    bad = tmp_path / "bad.jsonl"
    bad.write_text("\n".join(lines) + "\n")
    proc = subprocess.run(  # a child: numpy's warnings would go to its real stderr
        [sys.executable, "-W", "default", "-m", "idcmm.daemon", "calibrate", "solve", str(bad),
         "--nominal", str(sim["nominal"]), "--out", str(tmp_path / "cal.json")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2
    line = one_line(proc.stderr)
    assert "bad.jsonl:4" in line and "joint_deg[2]" in line, line
    assert not (tmp_path / "cal.json").exists()
    assert math.isfinite(json.loads(lines[4])["joint_deg"][0])  # the others were fine
