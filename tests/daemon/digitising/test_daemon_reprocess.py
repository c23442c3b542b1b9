"""``idcmmd reprocess``: a capture's joint readings through another calibration, with u."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.files import write_calibration
from idcmm.calibration.geometry import frame_3point
from idcmm.calibration.model import PARAMETER_NAMES, KinematicModel
from idcmm.calibration.presets import load_preset
from idcmm.calibration.solver.noise import NoiseModel
from idcmm.calibration.uncertainty import (
    BALL_FORM_MM,
    NO_COVARIANCE,
    CalibrationCovariance,
    point_uncertainty,
)
from idcmm.daemon.cli import main
from idcmm.daemon.digitising.framefile import frame_document, write_frame
from idcmm.daemon.digitising.pointfiles import CapturedPoint, PointWriter, read_points
from idcmm.daemon.service.points import Point, uncertainty_fields

POSES = np.array(
    [
        [35.0, 50.0, 330.0, 30.0, 160.0],
        [10.0, 62.0, 300.0, 80.0, 200.0],
        [60.0, 40.0, 340.0, 300.0, 100.0],
        [359.5, 55.0, 320.0, 10.0, 30.0],
    ]
)
SCATTER = np.array([0.004, 0.0, 0.01, 0.002])
SAMPLES = np.array([40, 1, 25, 60])
FREE = ("a2", "alpha2", "d3", "e2", "e4", "hx", "hy", "hz")


def with_covariance(m: KinematicModel) -> KinematicModel:
    rng = np.random.default_rng(5)
    a = rng.normal(size=(len(FREE), len(FREE)))
    scale = np.array([1e-3 if n.startswith("alpha") else 0.01 for n in FREE])
    cov = a @ a.T / len(FREE) * np.outer(scale, scale)
    held = {n: "held for the test" for n in PARAMETER_NAMES if n not in FREE}
    noise = NoiseModel.from_counts((16384, 16384, 8192, 4096, 4096), repeatability_deg=(0.005,) * 5)
    return m.replace(covariance=CalibrationCovariance(FREE, cov, held, noise))


@pytest.fixture
def files(tmp_path: Path) -> dict[str, Path]:
    """A capture taken with one calibration, and a new calibration (with covariance) and an old."""
    old = load_preset("paper-nominal")
    new = with_covariance(load_preset("paper-true"))
    paths = {"old": tmp_path / "old.json", "new": tmp_path / "new.json"}
    write_calibration(old, paths["old"])
    write_calibration(new, paths["new"])
    tips, axes = old.tip_and_stylus(POSES)
    for ext in (".csv", ".jsonl"):
        paths[ext] = tmp_path / f"capture{ext}"
        with PointWriter(paths[ext], {"idcmm capture": "arm a, calibration x"}) as w:
            for i, q in enumerate(POSES):
                kind = "scan" if SAMPLES[i] == 1 else "press"
                p = CapturedPoint(
                    i + 1, 100 + i, kind, "right", tuple(tips[i]), tuple(axes[i]),
                    float(SCATTER[i]), int(SAMPLES[i]), joint_deg=tuple(q),
                )  # fmt: skip
                w.add(p)
    return paths


def reprocess(*args: str | Path) -> int:
    return main(["reprocess", *map(str, args)])


def csv_rows(path: Path) -> list[dict[str, str]]:
    lines = [r for r in path.read_text().splitlines() if not r.startswith("#")]
    head = lines[0].split(",")
    return [dict(zip(head, r.split(","), strict=True)) for r in lines[1:]]


@pytest.mark.parametrize("source", [".csv", ".jsonl"])
def test_points_and_u_are_those_of_the_new_calibration(files, tmp_path, capsys, source):
    out = tmp_path / "re.csv"
    assert reprocess(files[source], "--calibration", files["new"], "--out", out) == 0
    new = with_covariance(load_preset("paper-true"))
    want = point_uncertainty(new, new.covariance, POSES, samples=SAMPLES, scatter_mm=SCATTER)
    rows = csv_rows(out)
    got = np.array([[float(r[c]) for c in ("x_mm", "y_mm", "z_mm")] for r in rows])
    u = np.array([[float(r[c]) for c in ("ux_mm", "uy_mm", "uz_mm")] for r in rows])
    np.testing.assert_allclose(got, want.points_mm, atol=6e-5)
    np.testing.assert_allclose(u, want.u_mm, atol=6e-7)
    assert [r["kind"] for r in rows] == ["press", "scan", "press", "press"]
    assert [float(rows[0][f"j{i}_deg"]) for i in range(1, 6)] == list(POSES[0])
    assert "4 points of" in capsys.readouterr().out
    # the old capture's points were another calibration's: they moved
    assert np.abs(got - read_points(files[source]).xyz_mm).max() > 0.01


def test_the_same_calibration_gives_the_daemons_own_uncertainty(files, tmp_path):
    out = tmp_path / "re.jsonl"
    assert reprocess(files[".csv"], "--calibration", files["new"], "--out", out) == 0
    docs = [json.loads(r) for r in out.read_text().splitlines()[1:]]
    new = with_covariance(load_preset("paper-true"))
    tips = new.tip_and_stylus(POSES)[0]
    for i, doc in enumerate(docs):
        std = (SCATTER[i], 0.0, 0.0)  # only its root sum of squares is kept in the file
        p = Point(0.0, 0, tuple(tips[i]), std, (0, 0, 1.0), int(SAMPLES[i]), 0, tuple(POSES[i]))
        daemon = uncertainty_fields(new, p)
        np.testing.assert_allclose(doc["u_mm"], daemon["u_mm"], atol=2e-6)
        np.testing.assert_allclose(doc["cov_mm2"], daemon["cov_mm2"], rtol=1e-4, atol=1e-12)


def test_frame_and_ball_move_the_points_and_turn_the_covariance(files, tmp_path):
    frame = frame_3point([[10, 20, 30.0]], [[50, 20, 30.0]], [[10, 60, 31.0]])
    fpath = tmp_path / "part.json"
    write_frame(fpath, frame_document(frame, "3-point", calibration=None, points={}))
    out = tmp_path / "re.jsonl"
    args = ("--calibration", files["new"], "--out", out, "--frame", fpath, "--ball-radius", "1.5")
    assert reprocess(files[".jsonl"], *args) == 0
    docs = [json.loads(r) for r in out.read_text().splitlines()[1:]]
    new = with_covariance(load_preset("paper-true"))
    tip, axis = new.tip_and_stylus(POSES)
    want = point_uncertainty(
        new, new.covariance, POSES, samples=SAMPLES, scatter_mm=SCATTER, ball_radius_mm=1.5
    ).transformed(frame.rotation, frame.matrix[:3, 3])
    for i, doc in enumerate(docs):
        np.testing.assert_allclose(doc["tip_mm"], frame.apply(tip[i] + 1.5 * axis[i])[0], atol=6e-5)
        np.testing.assert_allclose(doc["tip_mm"], want.points_mm[i], atol=6e-5)
        np.testing.assert_allclose(doc["cov_mm2"], want.covariance[i], rtol=1e-5, atol=1e-12)
    # the ball's radius adds along the stylus, and the stylus's own tilt times the radius
    bare = point_uncertainty(new, new.covariance, POSES, samples=SAMPLES, scatter_mm=SCATTER)
    ball = want.ball[0]
    np.testing.assert_allclose(np.trace(ball), BALL_FORM_MM**2, rtol=1e-9)
    assert np.trace(want.covariance[0]) > np.trace(bare.covariance[0])


def test_a_calibration_without_covariance_gives_points_and_says_why_not_u(files, tmp_path, capsys):
    out = tmp_path / "re.jsonl"
    assert reprocess(files[".csv"], "--calibration", files["old"], "--out", out) == 0
    docs = [json.loads(r) for r in out.read_text().splitlines()[1:]]
    assert all(d["u_note"] == NO_COVARIANCE and "u_mm" not in d for d in docs)
    assert NO_COVARIANCE in capsys.readouterr().err
    np.testing.assert_allclose([d["tip_mm"] for d in docs], read_points(files[".csv"]).xyz_mm,
                               atol=1.1e-4)  # fmt: skip


def test_any_csv_with_joint_columns_is_read(files, tmp_path):
    src = tmp_path / "mine.csv"
    src.write_text("j1_deg,j2_deg,j3_deg,j4_deg,j5_deg\n" + "\n".join(
        ",".join(f"{v:g}" for v in q) for q in POSES) + "\n")  # fmt: skip
    out = tmp_path / "re.ply"
    assert reprocess(src, "--calibration", files["new"], "--out", out) == 0
    back = read_points(out)
    np.testing.assert_allclose(back.xyz_mm, load_preset("paper-true").tip_and_stylus(POSES)[0],
                               atol=1e-3)  # fmt: skip
    assert "element vertex 0000000004" in out.read_text()


def test_an_existing_output_is_refused_then_replaced_keeping_a_backup(files, tmp_path, capsys):
    out = tmp_path / "re.csv"
    out.write_text("precious\n")
    args = (files[".csv"], "--calibration", files["new"], "--out", out)
    assert reprocess(*args) == 2
    assert "exists" in capsys.readouterr().err and out.read_text() == "precious\n"
    assert reprocess(*args, "--overwrite") == 0
    assert (tmp_path / "re.csv.bak").read_text() == "precious\n"
    assert len(csv_rows(out)) == 4


@pytest.mark.parametrize(
    ("content", "expect"),
    [
        ("x_mm,y_mm,z_mm\n1,2,3\n", "bad.csv:1: header: needs the joint readings' columns"),
        ("j1_deg,j2_deg,j3_deg,j4_deg,j5_deg\n1,2,3,4,5\n1,2,x,4,5\n",
         "bad.csv:3: j3_deg: expected a number, got 'x'"),
        ("j1_deg,j2_deg,j3_deg,j4_deg,j5_deg\n1,2,3,4,1e308\n",
         "bad.csv:2: j5_deg: '1e308' is not a joint reading in degrees"),
        ("# idcmm capture: a\nn,j1_deg,j2_deg,j3_deg,j4_deg,j5_deg\n1,,2,3,4,5\n",
         "bad.csv:3: j1_deg: empty: the point was captured without its joint readings"),
        ("j1_deg,j2_deg,j3_deg,j4_deg,j5_deg,samples\n1,2,3,4,5,0\n",
         "bad.csv:2: samples: expected a whole number ≥ 1, got '0'"),
    ],
)  # fmt: skip
def test_bad_readings_are_one_line_naming_file_line_and_field(files, tmp_path, capsys, content,
                                                              expect):  # fmt: skip
    src = tmp_path / "bad.csv"
    src.write_text(content)
    assert reprocess(src, "--calibration", files["new"], "--out", tmp_path / "o.csv") == 2
    err = capsys.readouterr().err
    assert expect in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "o.csv").exists()


def test_jsonl_without_readings_ply_input_and_bad_options(files, tmp_path, capsys):
    src = tmp_path / "old.jsonl"
    src.write_text('{"idcmm_points": 1}\n{"tip_mm": [1, 2, 3]}\n')
    cal = ("--calibration", files["new"])
    assert reprocess(src, *cal, "--out", tmp_path / "o.csv") == 2
    assert "old.jsonl:2: joint_deg: missing" in capsys.readouterr().err
    ply = tmp_path / "p.ply"
    ply.write_text("ply\n")
    assert reprocess(ply, *cal, "--out", tmp_path / "o.csv") == 2
    assert "read from .csv or .jsonl" in capsys.readouterr().err
    assert reprocess(files[".csv"], *cal, "--out", tmp_path / "o.txt") == 2
    assert "unknown point format" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # a usage error: argparse's exit 2, one line
        reprocess(files[".csv"], *cal, "--out", tmp_path / "o.csv", "--ball-radius", "-1")
    assert exc.value.code == 2 and "--ball-radius" in capsys.readouterr().err
    assert reprocess(files[".csv"], "--calibration", tmp_path / "none.json", "--out",
                     tmp_path / "o.csv") == 2  # fmt: skip
    assert "none.json: cannot read" in capsys.readouterr().err
