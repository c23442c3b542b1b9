"""``fit`` and ``frame define`` with ``--calibration``: each quantity's u and U (k = 2).

The stated uncertainties are checked against a Monte Carlo that never touches
the propagation code: calibrations drawn from the file's covariance, each
reading drawn from the noise model, the ball's radius drawn from its form,
the points re-made with the drawn arm (``KinematicModel.from_vector``) and
fitted again; the spread of the refits is the uncertainty.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.files import write_calibration
from idcmm.calibration.geometry import fit_sphere, frame_3point
from idcmm.calibration.model import PARAMETER_NAMES, KinematicModel
from idcmm.calibration.presets import load_preset
from idcmm.calibration.simulation.virtual_arm import VirtualArm
from idcmm.calibration.solver.noise import NoiseModel
from idcmm.calibration.uncertainty import BALL_FORM_MM, NO_COVARIANCE, CalibrationCovariance
from idcmm.daemon.cli import main
from idcmm.daemon.digitising.budget import NO_CALIBRATION
from idcmm.daemon.digitising.framefile import read_frame
from idcmm.daemon.digitising.pointfiles import CapturedPoint, PointWriter

FREE = ("a2", "a3", "alpha2", "alpha3", "d3", "d4", "e2", "e3", "e4", "hx", "hy", "hz")
BALL_MM = 1.0
DRAWS = 500
#: The relative error of a standard deviation from DRAWS normal draws is 1/sqrt(2·DRAWS),
#: 3.2 %; four of those.
REL = 4 / math.sqrt(2 * DRAWS)


def calibrated() -> KinematicModel:
    """Table 2 with a covariance of the size a guided session gives (µm and millidegrees)."""
    rng = np.random.default_rng(11)
    a = rng.normal(size=(len(FREE), len(FREE)))
    scale = np.array([2e-3 if n.startswith("alpha") else 0.008 for n in FREE])
    cov = (a @ a.T / len(FREE) + 0.2 * np.eye(len(FREE))) * np.outer(scale, scale)
    held = {n: "held for the test" for n in PARAMETER_NAMES if n not in FREE}
    noise = NoiseModel.from_counts((16384, 16384, 8192, 4096, 4096), repeatability_deg=(0.004,) * 5)
    covariance = CalibrationCovariance(FREE, cov, held, noise)
    return load_preset("paper-true").replace(covariance=covariance)


def sphere_readings(model: KinematicModel, n: int = 20) -> np.ndarray:
    """Joint readings (n, 5) of a ball of 1 mm on a 25.4 mm sphere in front of the arm."""
    arm = VirtualArm(model, noise_deg=0.0)
    rng = np.random.default_rng(4)
    centre = np.array([300.0, 60.0, 60.0])
    polar = np.radians(np.concatenate(([0.0], rng.uniform(15.0, 65.0, n - 1))))
    turn = np.radians(rng.uniform(0.0, 360.0, n))
    normals = np.column_stack(
        (np.sin(polar) * np.cos(turn), np.sin(polar) * np.sin(turn), np.cos(polar))
    )
    gamma = arm.solve_ik(centre + (12.7 + BALL_MM) * normals, -normals)
    return arm.readings(gamma, noise=False)


def write_capture(path: Path, model: KinematicModel, q: np.ndarray) -> Path:
    tips, axes = model.tip_and_stylus(q)
    with PointWriter(path, {"idcmm capture": "arm a, calibration x"}) as w:
        for i in range(len(q)):
            w.add(CapturedPoint(i + 1, i, "press", "right", tuple(tips[i]), tuple(axes[i]), 0.0, 1,
                                joint_deg=tuple(q[i])))  # fmt: skip
    return path


def drawn_points(
    model: KinematicModel, q: np.ndarray, rng: np.random.Generator, ball_mm: float = 0.0
) -> np.ndarray:
    """The points of readings ``q`` as one drawn arm, drawn readings and a drawn ball make them."""
    cov = model.covariance
    assert cov is not None
    x = model.to_vector()
    x[cov.index] += rng.multivariate_normal(np.zeros(len(cov.free)), cov.covariance)
    arm = KinematicModel.from_vector(x, beta_deg=model.beta_deg)
    sd = np.sqrt(cov.noise.joint_variance_deg2())
    tips, axes = arm.tip_and_stylus(q + rng.normal(size=q.shape) * sd)
    return tips + (ball_mm * rng.normal()) * axes


@pytest.fixture
def cal(tmp_path: Path) -> tuple[KinematicModel, Path]:
    model = calibrated()
    path = tmp_path / "cal.json"
    write_calibration(model, path)
    return model, path


def run(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_sphere_u_agrees_with_refits_of_drawn_calibrations(cal, tmp_path, capsys):
    model, cal_path = cal
    q = sphere_readings(model)
    points = write_capture(tmp_path / "sphere.csv", model, q)
    args = ("fit", "sphere", points, "--ball-radius", BALL_MM, "--calibration", cal_path)
    code, out, err = run(capsys, *args, "--json")
    assert code == 0, err
    budget = json.loads(out)["budget"]
    assert budget["calibration"] == model.digest() and budget["k"] == 2
    rng = np.random.default_rng(7)
    fits = [fit_sphere(drawn_points(model, q, rng, BALL_FORM_MM), BALL_MM) for _ in range(DRAWS)]
    diameter = np.array([f.params["diameter_mm"] for f in fits])
    centre = np.array([f.params["centre_mm"] for f in fits])
    d = budget["diameter_mm"]
    assert d["u"] == pytest.approx(diameter.std(), rel=REL)
    assert d["U"] == pytest.approx(2 * d["u"])
    np.testing.assert_allclose(budget["centre_mm"]["u"], centre.std(axis=0), rtol=REL)
    # the parts: a drawn arm alone (no reading noise, no ball) gives the calibration's
    cov = model.covariance
    cal_only = []
    for _ in range(200):
        x = model.to_vector()
        x[cov.index] += rng.multivariate_normal(np.zeros(len(FREE)), cov.covariance)
        tips = KinematicModel.from_vector(x, beta_deg=model.beta_deg).tip_and_stylus(q)[0]
        cal_only.append(fit_sphere(tips, BALL_MM).params["diameter_mm"])
    assert d["calibration"] == pytest.approx(np.std(cal_only), rel=4 / math.sqrt(400))
    assert d["ball"] == pytest.approx(2 * BALL_FORM_MM, rel=1e-3)
    assert d["form"] < 1e-3  # the points lie on the sphere: nothing beyond the budget
    # the text says the same
    code, text, _ = run(capsys, *args)
    assert code == 0
    assert f"diameter_mm      u {d['u']:.4f}  U {d['U']:.4f}" in text
    assert "U = 2 u" in text


def test_frame_u_agrees_with_refits_and_is_kept_in_the_frame_file(cal, tmp_path, capsys):
    model, cal_path = cal
    q = np.array(
        [[20.0, 50.0, 330.0, 30.0, 160.0], [45.0, 62.0, 300.0, 80.0, 200.0],
         [10.0, 40.0, 340.0, 300.0, 100.0]]
    )  # fmt: skip
    files = [write_capture(tmp_path / f"{n}.csv", model, q[i : i + 1])
             for i, n in enumerate(("o", "x", "xy"))]  # fmt: skip
    out = tmp_path / "part.json"
    code, text, err = run(capsys, "frame", "define", "--method", "3-point", "--origin", files[0],
                          "--x", files[1], "--xy", files[2], "--out", out,
                          "--calibration", cal_path)  # fmt: skip
    assert code == 0, err
    frame, doc = read_frame(out)
    assert doc.uncertainty is not None
    budget = doc.uncertainty
    assert "origin_mm" in text and "rotation_deg" in text and "U = 2 u" in text
    r0, o0 = frame.rotation, frame.origin_mm
    rng = np.random.default_rng(9)
    shifts, turns = [], []
    for _ in range(DRAWS):
        p = drawn_points(model, q, rng)
        f = frame_3point(p[:1], p[1:2], p[2:])
        shifts.append(r0 @ (f.origin_mm - o0))
        e = f.rotation @ r0.T  # a small turn about the part axes: I + [w]x
        turns.append(np.degrees([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]]) / 2)
    np.testing.assert_allclose(budget["origin_mm"]["u"], np.std(shifts, axis=0), rtol=REL)
    np.testing.assert_allclose(budget["rotation_deg"]["u"], np.std(turns, axis=0), rtol=REL)
    np.testing.assert_allclose(budget["origin_mm"]["U"], 2 * np.array(budget["origin_mm"]["u"]))


def test_without_calibration_it_says_how_and_with_a_wrong_one_it_refuses(cal, tmp_path, capsys):
    model, cal_path = cal
    q = sphere_readings(model)
    points = write_capture(tmp_path / "sphere.csv", model, q)
    code, text, _ = run(capsys, "fit", "sphere", points)
    assert code == 0 and NO_CALIBRATION in text
    # a calibration without covariance: why not
    bare = tmp_path / "bare.json"
    write_calibration(load_preset("paper-true"), bare)
    code, _, err = run(capsys, "fit", "sphere", points, "--calibration", bare)
    assert code == 2 and NO_COVARIANCE in err and "sphere.csv" in err
    # a calibration the points were not captured with: refused, with what to do
    other = tmp_path / "other.json"
    moved = load_preset("paper-nominal").replace(covariance=model.covariance)
    write_calibration(moved, other)
    code, _, err = run(capsys, "fit", "sphere", points, "--calibration", other)
    assert code == 2 and "captured with another calibration" in err and "reprocess" in err
    # a point file without joint readings
    plain = tmp_path / "plain.csv"
    plain.write_text("x_mm,y_mm,z_mm\n1,0,0\n0,1,0\n0,0,1\n-1,0,0\n0,0,-1\n")
    code, _, err = run(capsys, "fit", "sphere", plain, "--calibration", cal_path)
    assert code == 2 and "plain.csv" in err and "j1_deg" in err
    code, _, err = run(capsys, "fit", "sphere", points, "--calibration", tmp_path / "none.json")
    assert code == 2 and "none.json" in err
