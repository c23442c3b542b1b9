"""``idcmmd fit`` and ``idcmmd frame define`` on real point files, through the command line."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

from idcmm.calibration.fileio import FileFormatError
from idcmm.daemon.cli import main
from idcmm.daemon.digitising.framefile import read_frame
from idcmm.daemon.digitising.pointfiles import CapturedPoint, PointWriter


def write_points(path, xyz, axes=None, comments=None) -> None:
    axes = np.tile([0.0, 0.0, -1.0], (len(xyz), 1)) if axes is None else axes
    with PointWriter(path, comments or {"idcmm capture": "arm t, calibration feedc0de"}) as w:
        for i, (p, a) in enumerate(zip(xyz, axes, strict=True)):
            w.add(CapturedPoint(i + 1, i, "press", "right", tuple(p), tuple(a), 0.0, 10))


def run(capsys, *argv) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_fit_sphere_json_recovers_a_reference_ball(tmp_path, capsys):
    rng = np.random.default_rng(11)
    centre, radius, ball = np.array([120.0, 40.0, -15.0]), 12.7, 1.0
    d = rng.normal(size=(30, 3))
    d[:, 2] = np.abs(d[:, 2])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = centre + d * (radius + ball + rng.normal(0, 0.005, (30, 1)))
    path = tmp_path / "sphere.ply"
    write_points(path, pts, -d)
    code, out, err = run(capsys, "fit", "sphere", str(path), "--ball-radius", "1", "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["n"] == 30
    unc = doc["uncertainty"]
    assert abs(doc["diameter_mm"] - 2 * radius) < 4 * unc["diameter_mm"]
    assert np.all(np.abs(np.array(doc["centre_mm"]) - centre) < 4 * np.array(unc["centre_mm"]))
    assert doc["form_mm"] == pytest.approx(doc["residual_max_mm"] - doc["residual_min_mm"])
    code, text, _ = run(capsys, "fit", "sphere", str(path), "--ball-radius", "1")
    assert code == 0 and "diameter_mm" in text and "form_mm" in text


def test_fit_plane_with_ball_moves_towards_the_material(tmp_path, capsys):
    xy = np.random.default_rng(2).uniform(0, 50, (6, 2))
    path = tmp_path / "top.csv"
    write_points(path, np.column_stack((xy, np.full(6, 10.0))))  # stylus down: material below
    code, out, err = run(capsys, "fit", "plane", str(path), "--ball-radius", "2", "--json")
    assert code == 0, err
    doc = json.loads(out)
    np.testing.assert_allclose(doc["normal"], [0, 0, 1], atol=1e-12)
    assert doc["point_mm"][2] == pytest.approx(8.0)


@pytest.mark.parametrize(
    "content, expect",
    [
        ("a,b,c\n1,2,3\n", "x_mm"),
        ("x_mm,y_mm,z_mm\n1,2,3\n1,oops,3\n", ":3: y_mm: expected a number"),
        ("x_mm,y_mm,z_mm\n", "holds no points"),
    ],
)
def test_fit_bad_files_are_one_line_naming_file_and_field(tmp_path, capsys, content, expect):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    code, _, err = run(capsys, "fit", "plane", str(path))
    assert code == 2
    assert str(path) in err and expect in err and len(err.strip().splitlines()) == 1


def test_fit_degenerate_points_fail_with_the_reason(tmp_path, capsys):
    path = tmp_path / "line.xyz"
    path.write_text("0 0 0\n1 1 1\n2 2 2\n")
    code, _, err = run(capsys, "fit", "plane", str(path))
    assert code == 1 and "collinear" in err


def test_frame_define_321_from_files_recovers_the_part(tmp_path, capsys):
    rng = np.random.default_rng(4)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q if np.linalg.det(q) > 0 else -q
    t = np.array([300.0, -120.0, 45.0])

    def base(part):
        return np.asarray(part) @ q.T + t

    plane = np.column_stack((rng.uniform(5, 80, 6), rng.uniform(5, 80, 6), np.zeros(6)))
    line = np.column_stack((np.linspace(10, 90, 4), np.zeros(4), rng.uniform(2, 9, 4)))
    origin = [[0.0, 30.0, 5.0]]
    files = {}
    for name, pts in (("plane", plane), ("line", line), ("origin", origin)):
        files[name] = tmp_path / f"{name}.csv"
        write_points(files[name], base(pts), np.tile(-q[:, 2], (len(pts), 1)))
    out = tmp_path / "part.json"
    code, text, err = run(capsys, "frame", "define", "--plane", str(files["plane"]),
                          "--line", str(files["line"]), "--origin", str(files["origin"]),
                          "--out", str(out))  # fmt: skip
    assert code == 0, err
    frame, doc = read_frame(out)
    # written with 4 decimals: the frame is as good as the points' rounding
    np.testing.assert_allclose(frame.rotation, q.T, atol=1e-5)
    np.testing.assert_allclose(frame.origin_mm, t, atol=1e-3)
    assert doc.calibration == "feedc0de" and doc.residuals["plane"].n == 6
    assert "origin" in text and "plane" in text


def test_frame_define_3point_and_usage_errors(tmp_path, capsys):
    for name, p in (("o", [0, 0, 0]), ("x", [10, 0, 0]), ("xy", [3, 7, 0])):
        write_points(tmp_path / f"{name}.csv", [p])
    out = tmp_path / "f.json"
    args = ("--origin", str(tmp_path / "o.csv"), "--x", str(tmp_path / "x.csv"))
    code, _, err = run(capsys, "frame", "define", "--method", "3-point", *args, "--out", str(out))
    assert code == 2 and "--xy" in err and not out.exists()
    code, _, err = run(capsys, "frame", "define", "--method", "3-point", *args,
                       "--xy", str(tmp_path / "xy.csv"), "--out", str(out))  # fmt: skip
    assert code == 0, err
    frame, _ = read_frame(out)
    np.testing.assert_allclose(frame.matrix, np.eye(4), atol=1e-12)
    code, _, err = run(capsys, "frame", "define", "--plane", str(tmp_path / "o.csv"), *args,
                       "--out", str(out))  # fmt: skip
    assert code == 2 and "--x does not belong" in err


def test_frame_file_that_is_not_rigid_is_refused_naming_the_field(tmp_path):
    path = tmp_path / "bent.json"
    m = np.eye(4)
    m[0, 0] = 1.01
    doc = {"format": "idcmm-frame/1", "method": "3-point", "matrix": m.tolist(),
           "origin_mm": [0, 0, 0], "calibration": None, "created_t_ns": 1}  # fmt: skip
    path.write_text(json.dumps(doc))
    with pytest.raises(FileFormatError, match=r"matrix.*orthonormal"):
        read_frame(path)


def test_frame_define_takes_the_plane_live_with_the_pedal(tmp_path):
    from daemon_helpers import FakeDaemon, endpoint, idcmmd

    write_points(tmp_path / "line.csv", [[10, 0, 5.0], [90, 0, 5.0]])
    write_points(tmp_path / "origin.csv", [[0, 40, 5.0]])
    out = tmp_path / "live.json"
    d = FakeDaemon(f"live{os.getpid()}", "feedc0de")
    try:
        child = idcmmd("frame", "define", "--plane", "-", "--line", str(tmp_path / "line.csv"),
                       "--origin", str(tmp_path / "origin.csv"), "--out", str(out),
                       "--arm", f"live{os.getpid()}", "--connect", endpoint(d.port),
                       "--ball-radius", "1")  # fmt: skip
        d.wait_subscriber(d.point)
        presses = [("right", [0, 0, 1.0]), ("right", [50, 0, 1.0]), ("left", [0, 0, 0.0]),
                   ("right", [0, 50, 1.0]), ("left", [0, 0, 0.0])]  # fmt: skip
        for i, (pedal, tip) in enumerate(presses):
            msg = {"seq": i + 1, "t_ns": i, "pedal": pedal, "button": 0, "tip_mm": tip,
                   "std_mm": [0, 0, 0], "axis": [0, 0, -1.0], "n": 9, "window_s": 0.25,
                   "calibration": "feedc0de"}  # fmt: skip
            d.point.put(json.dumps(msg))
            time.sleep(0.2)
        assert child.wait(20) == 0, child.stderr
    finally:
        d.close()
    # a left press before the third point is refused; the ball moves z 1 -> 0 (down the stylus)
    assert "plane needs at least 3 points" in child.stdout
    frame, doc = read_frame(out)
    np.testing.assert_allclose(frame.matrix, np.eye(4), atol=1e-9)
    assert doc.calibration == "feedc0de" and doc.residuals["plane"].n == 3


def test_a_ply_from_other_software_is_read_and_garbage_is_one_clear_error(tmp_path, capsys):
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    from idcmm.daemon.digitising.pointfiles import read_points

    mesh = tmp_path / "scan.ply"
    mesh.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nproperty uchar red\nelement face 1\n"
        "property list uchar int vertex_indices\nend_header\n"
        "0 0 0 255\n1 0 0 255\n0 1 0 255\n3 0 1 2\n"
    )
    back = read_points(mesh)
    np.testing.assert_array_equal(back.xyz_mm, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    assert back.axes is None

    vocabulary = ["ply", "format ascii 1.0", "format binary_little_endian 1.0", "element vertex 2",
                  "element vertex x", "element face 1", "property float x", "property float y",
                  "property float z", "property float nx", "end_header", "1 2 3", "nan 1 2",
                  "1e999 0 0", "1 2 3 4 5 6", "1 2", "x_mm,y_mm,z_mm", "x_mm,y_mm,z_mm,ax,ay,az",
                  "1,2,3", "1,2", "a,b,c", '{"tip_mm": [1, 2, 3]}', '{"tip_mm": [1, 2]}',
                  '{"tip_mm": [1, 2, null], "axis": [0, 0]}', '{"idcmm_points": 1}', "[1]",
                  "# key: value", ""]  # fmt: skip
    ply = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
    headers = ["", "x_mm,y_mm,z_mm", ply + "property float z\nend_header", '{"idcmm_points": 1}']
    lines = st.tuples(
        st.sampled_from(headers), st.lists(st.sampled_from(vocabulary), max_size=12)
    ).map(lambda t: "\n".join([t[0], *t[1]]))
    exts = st.sampled_from([".csv", ".xyz", ".ply", ".jsonl"])
    quiet = settings(
        max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
    )

    @quiet
    @given(exts, st.one_of(lines, st.text(max_size=200)))
    def garbage(ext, text):
        path = tmp_path / f"g{ext}"
        path.write_text(text)
        try:
            read_points(path)
        except FileFormatError as exc:  # anything else fails the test
            assert str(path) in str(exc) and "\n" not in str(exc)

    garbage()
