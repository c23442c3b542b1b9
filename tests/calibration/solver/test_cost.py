"""The Eq. 12 residuals and their Jacobian against independent derivations."""

from __future__ import annotations

import numpy as np
import pytest

from idcmm.calibration.model import KinematicModel
from idcmm.calibration.presets import load_preset
from idcmm.calibration.solver.cost import (
    DEFAULT_WEIGHTS,
    FixtureCost,
    hole_distance_errors,
    kinematics,
    kinematics_many,
)

RNG = np.random.default_rng(42)
Q = RNG.uniform(0.0, 360.0, size=(24, 5))


@pytest.fixture(scope="module")
def truth() -> KinematicModel:
    return load_preset("paper-true")


def test_kinematics_agrees_with_the_model(truth: KinematicModel) -> None:
    p, z, _, _ = kinematics(truth.to_vector(), Q, truth.beta_deg)
    tp, tz = truth.tip_and_axis(Q)
    np.testing.assert_allclose(p, tp, atol=1e-10)
    np.testing.assert_allclose(z, tz, atol=1e-13)
    # with a beta angle too (not one of the unknowns, but carried)
    beta = (0.0, 0.3, -0.2, 0.0, 0.1)
    bent = KinematicModel.from_vector(truth.to_vector(), beta_deg=beta)
    p, z, _, _ = kinematics(truth.to_vector(), Q, beta)
    bp, bz = bent.tip_and_axis(Q)
    np.testing.assert_allclose(p, bp, atol=1e-10)
    xs = np.stack((truth.to_vector(), load_preset("paper-nominal").to_vector()))
    pm, zm = kinematics_many(xs, Q, beta)
    np.testing.assert_allclose(pm[0], bp, atol=1e-10)
    np.testing.assert_allclose(zm[0], bz, atol=1e-13)


def test_residuals_by_hand() -> None:
    # Two readings whose tips and axes we know: the nominal model at zero angles
    # and with joint 1 turned by 90 degrees (a pure rotation about the base z axis).
    model = load_preset("paper-nominal")
    q0 = np.zeros((1, 5))
    q1 = np.array([[90.0, 0.0, 0.0, 0.0, 0.0]])
    p0, z0 = model.tip_and_axis(q0)
    p1, z1 = model.tip_and_axis(q1)
    cost = FixtureCost.build(q0, q1)
    t = cost.terms(model.to_vector())[0]
    assert t[0] == pytest.approx(40.05 - float(np.linalg.norm(p0 - p1)))
    assert t[1] == pytest.approx(1.0 - float(z0[0] @ z1[0]))
    np.testing.assert_allclose(t[2:], np.cross(z0[0], z1[0]), atol=1e-15)
    w = np.sqrt(np.array(DEFAULT_WEIGHTS))
    np.testing.assert_allclose(cost.residuals(model.to_vector()), t * w)
    assert cost(model.to_vector()) == pytest.approx(float(np.sum((t * w) ** 2)))


def test_jacobian_matches_central_differences(truth: KinematicModel) -> None:
    cost = FixtureCost.build(Q[:12], Q[12:], beta_deg=(0.0, 0.2, 0.0, 0.0, 0.0))
    x = truth.to_vector()
    _, jac = cost.residuals_and_jacobian(x)
    numeric = np.empty_like(jac)
    for k in range(x.size):
        h = 1e-6 * max(1.0, abs(x[k])) if k < 25 or k > 27 else 1e-6
        xp, xm = x.copy(), x.copy()
        xp[k] += h
        xm[k] -= h
        numeric[:, k] = (cost.residuals(xp) - cost.residuals(xm)) / (2 * h)
    np.testing.assert_allclose(jac, numeric, rtol=1e-5, atol=1e-5 * np.abs(jac).max())


def test_cost_many_matches_single_evaluations(truth: KinematicModel) -> None:
    cost = FixtureCost.build(Q[:12], Q[12:], weights=(1.0, 2.0, 3.0, 4.0, 5.0))
    xs = truth.to_vector() + RNG.normal(0.0, 0.01, size=(4, 29))
    np.testing.assert_allclose(cost.cost_many(xs), [cost(x) for x in xs], rtol=1e-12)


def test_validation_errors_are_distance_and_angle(truth: KinematicModel) -> None:
    dist, ang = hole_distance_errors(truth.to_vector(), Q[:3], Q[3:6], 40.05)
    p, z = truth.tip_and_axis(Q[:6])
    expect = np.abs(40.05 - np.linalg.norm(p[:3] - p[3:], axis=1))
    np.testing.assert_allclose(dist, expect)
    cos = np.clip(np.sum(z[:3] * z[3:], axis=1), -1, 1)
    np.testing.assert_allclose(ang, np.degrees(np.arccos(cos)), atol=1e-6)


def test_bad_input_names_the_argument() -> None:
    with pytest.raises(ValueError, match="`q0`"):
        FixtureCost.build(np.zeros((3, 4)), np.zeros((3, 5)))
    with pytest.raises(ValueError, match="same shape"):
        FixtureCost.build(np.zeros((3, 5)), np.zeros((2, 5)))
    with pytest.raises(ValueError, match="`weights`"):
        FixtureCost.build(np.zeros((3, 5)), np.zeros((3, 5)), weights=(1.0, -1.0, 0, 0, 0))
    with pytest.raises(ValueError, match="`x`"):
        FixtureCost.build(np.zeros((3, 5)), np.zeros((3, 5))).residuals(np.zeros(28))


def test_reading_jacobian_matches_central_differences(truth: KinematicModel) -> None:
    cost = FixtureCost.build(Q[:6], Q[6:12])
    x = truth.to_vector()
    g = cost.reading_jacobian(x)
    h = 1e-6
    for col in range(10):
        hole, joint = divmod(col, 5)
        qa = [cost.q0.copy(), cost.q1.copy()]
        qb = [cost.q0.copy(), cost.q1.copy()]
        qa[hole][:, joint] += h
        qb[hole][:, joint] -= h
        num = (FixtureCost.build(*qa).terms(x) - FixtureCost.build(*qb).terms(x)) / (2 * h)
        np.testing.assert_allclose(g[:, :, col], num, rtol=1e-5, atol=1e-7)
