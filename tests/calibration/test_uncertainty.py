"""Point uncertainties against finite differences and a Monte Carlo of the same budget."""

from __future__ import annotations

import numpy as np
import pytest

from idcmm.calibration.model import PARAMETER_NAMES, SLICE_E, SLICE_F, KinematicModel
from idcmm.calibration.presets import load_preset
from idcmm.calibration.solver.cost import kinematics_many
from idcmm.calibration.solver.noise import NoiseModel
from idcmm.calibration.uncertainty import (
    CalibrationCovariance,
    contact_jacobians,
    point_uncertainty,
    reading_variance,
)

#: Poses of the paper arm (readings θ, degrees) in its working volume.
POSES = np.array(
    [
        [35.0, 50.0, 330.0, 30.0, 160.0],
        [10.0, 62.0, 300.0, 80.0, 200.0],
        [60.0, 40.0, 340.0, 300.0, 100.0],
    ]
)
FREE = ("a2", "alpha2", "d3", "e2", "e4", "f3", "hx", "hy", "hz")


def noise(repeatability: tuple[float, ...] = (0.004, 0.005, 0.003, 0.006, 0.008)) -> NoiseModel:
    return NoiseModel.from_counts((16384, 16384, 8192, 4096, 4096), repeatability_deg=repeatability)


def model(sign: float = 1.0) -> KinematicModel:
    m = load_preset("paper-true")
    hx, hy, hz = m.tip_mm
    return m.replace(tip_mm=(hx, hy, sign * abs(hz)))


def covariance(rng: np.random.Generator) -> CalibrationCovariance:
    a = rng.normal(size=(len(FREE), len(FREE)))
    scale = np.array([0.01 if n[0] in "adh" else 0.002 if n[0] in "ae" else 1e-5 for n in FREE])
    cov = (a @ a.T / len(FREE)) * np.outer(scale, scale)
    held = {n: "held for the test" for n in PARAMETER_NAMES if n not in FREE}
    return CalibrationCovariance(FREE, cov, held, noise())


def contact(m: KinematicModel, q: np.ndarray, radius: float) -> np.ndarray:
    p, s = m.tip_and_stylus(q)
    return p + radius * s


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("radius", [0.0, 3.0])
def test_parameter_jacobian_matches_finite_differences(sign: float, radius: float) -> None:
    m = model(sign)
    point, stylus, d_param, _ = contact_jacobians(m, POSES, radius)
    np.testing.assert_allclose(point, contact(m, POSES, radius), atol=1e-9)
    np.testing.assert_allclose(stylus, m.tip_and_stylus(POSES)[1], atol=1e-12)
    x = m.to_vector()
    for k, name in enumerate(PARAMETER_NAMES[:-1]):  # D is not part of the arm
        h = 1e-7 if name.startswith("f") else 1e-5
        up, down = x.copy(), x.copy()
        up[k] += h
        down[k] -= h
        fd = (
            contact(KinematicModel.from_vector(up, beta_deg=m.beta_deg), POSES, radius)
            - contact(KinematicModel.from_vector(down, beta_deg=m.beta_deg), POSES, radius)
        ) / (2 * h)
        np.testing.assert_allclose(d_param[:, :, k], fd, atol=2e-5, err_msg=name)
    np.testing.assert_array_equal(d_param[:, :, -1], 0.0)


@pytest.mark.parametrize("radius", [0.0, 3.0])
def test_joint_jacobian_matches_finite_differences(radius: float) -> None:
    m = model()
    _, _, _, d_joint = contact_jacobians(m, POSES, radius)
    h = 1e-5
    for j in range(5):
        up, down = POSES.copy(), POSES.copy()
        up[:, j] += h
        down[:, j] -= h
        fd = (contact(m, up, radius) - contact(m, down, radius)) / (2 * h)
        np.testing.assert_allclose(d_joint[:, :, j], fd, atol=2e-6)


def test_reading_variance_by_hand() -> None:
    n = noise((0.01, 0.02, 0.0, 0.0, 0.001))
    res2 = np.square(n.resolution_deg)
    var = reading_variance(n, 2, joint_std_deg=[[0.04, 0, 0, 0, 0], [0, 0, 0.3, 0, 0]],
                           samples=[4, 9])  # fmt: skip
    np.testing.assert_allclose(
        var - res2,
        [
            [1e-4 + 0.04**2 / 4, 4e-4, 0.0, 0.0, 1e-6],
            [1e-4, 4e-4, 0.3**2 / 9, 0.0, 1e-6],
        ],
    )
    # one count of a 4096-count joint: q = 0.0879°, q²/12 = 6.4e-4 deg²
    assert res2[4] == pytest.approx((360 / 4096) ** 2 / 12)
    with pytest.raises(ValueError, match="samples"):
        reading_variance(n, 1, joint_std_deg=[0.1] * 5, samples=[0])


def test_budget_agrees_with_a_monte_carlo_of_parameters_and_readings() -> None:
    rng = np.random.default_rng(7)
    m = model()
    cov = covariance(rng)
    radius, form = 2.0, 0.004
    u = point_uncertainty(m, cov, POSES, ball_radius_mm=radius, ball_form_mm=form)
    n = 20000
    x = m.to_vector()
    draws = x + np.zeros((n, x.size))
    draws[:, cov.index] += rng.multivariate_normal(np.zeros(len(FREE)), cov.covariance, size=n)
    sd = np.sqrt(noise().joint_variance_deg2())
    pts = np.empty((n, len(POSES), 3))
    ball = radius + form * rng.normal(size=(n, 1))  # one ball for every point of a draw
    for k, pose in enumerate(POSES):
        # a reading error δ of joint i is an offset f_i·δ of that reading alone (Eq. 11)
        xs = draws.copy()
        xs[:, SLICE_E] += rng.normal(size=(n, 5)) * sd * x[SLICE_F]
        p, z = kinematics_many(xs, pose[None, :], m.beta_deg)
        pts[:, k] = p[:, 0] + ball * z[:, 0]
    flat = pts.reshape(n, -1)
    empirical = np.cov(flat, rowvar=False)
    predicted = u.joint_covariance()
    scale = np.sqrt(np.outer(np.diag(predicted), np.diag(predicted)))
    # 20000 draws: a correlation's sampling error is about 1/√n = 0.007
    np.testing.assert_allclose(empirical / scale, predicted / scale, atol=0.04)
    np.testing.assert_allclose(np.sqrt(np.diag(empirical)), u.u_mm.ravel(), rtol=0.03)


def test_the_calibration_part_is_shared_and_the_joint_part_is_not() -> None:
    u = point_uncertainty(model(), covariance(np.random.default_rng(1)), POSES)
    full = u.joint_covariance()
    f = u.calibration_factor
    np.testing.assert_allclose(full[0:3, 3:6], f[0] @ f[1].T)
    np.testing.assert_allclose(full[0:3, 0:3], u.covariance[0])
    assert np.all(np.linalg.eigvalsh(u.joints) > 0)
    np.testing.assert_array_equal(u.ball, 0.0)  # no ball radius: the tip itself
    both = u.concatenate([u.select([0]), u.select([1, 2])])
    np.testing.assert_allclose(both.joint_covariance(), full)


def test_a_part_frame_rotates_every_part() -> None:
    u = point_uncertainty(model(), covariance(np.random.default_rng(2)), POSES, ball_radius_mm=1)
    c, s = np.cos(0.3), np.sin(0.3)
    r = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    moved = u.transformed(r, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(moved.points_mm, u.points_mm @ r.T + [1.0, 2.0, 3.0])
    big = np.kron(np.eye(len(POSES)), r)
    np.testing.assert_allclose(moved.joint_covariance(), big @ u.joint_covariance() @ big.T)
    sub = u.select([2, 0])
    np.testing.assert_allclose(sub.covariance, u.covariance[[2, 0]])


def test_a_bad_covariance_is_refused() -> None:
    nm = noise()
    with pytest.raises(ValueError, match="unknown parameter"):
        CalibrationCovariance(("a1", "zz"), np.eye(2), {}, nm)
    with pytest.raises(ValueError, match="named twice"):
        CalibrationCovariance(("a1",), np.eye(1), {"a1": "why"}, nm)
    with pytest.raises(ValueError, match=r"\(2, 2\)"):
        CalibrationCovariance(("a1", "a2"), np.eye(3), {}, nm)
    with pytest.raises(ValueError, match="symmetric"):
        CalibrationCovariance(("a1", "a2"), np.array([[1.0, 0.5], [0.0, 1.0]]), {}, nm)
    with pytest.raises(ValueError, match="semi-definite"):
        CalibrationCovariance(("a1", "a2"), np.array([[1.0, 2.0], [2.0, 1.0]]), {}, nm)
