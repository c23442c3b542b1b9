"""The verification figures' U against a Monte Carlo of the same budget, and the decision rules."""

from __future__ import annotations

import numpy as np
import pytest

from idcmm.calibration.decision import Conformance, DecisionRule, decide, margin_mm, worst
from idcmm.calibration.figure_uncertainty import Readings, length_expanded, spat_expanded
from idcmm.calibration.model import PARAMETER_NAMES, SLICE_E, SLICE_F, KinematicModel
from idcmm.calibration.planning.placements import plan_placements
from idcmm.calibration.presets import load_preset
from idcmm.calibration.simulation.virtual_arm import VirtualArm
from idcmm.calibration.solver.cost import kinematics_many
from idcmm.calibration.solver.noise import NoiseModel
from idcmm.calibration.uncertainty import CalibrationCovariance
from idcmm.calibration.verify import length_test, spat_test

FREE = ("a2", "alpha2", "d3", "e2", "e3", "f3", "hx", "hy", "hz")
SEAT = 0.004


def calibrated(rng: np.random.Generator) -> KinematicModel:
    """The paper's true arm with a made-up covariance and noise model."""
    a = rng.normal(size=(len(FREE), len(FREE)))
    scale = np.array([0.01 if n[0] in "dh" else 0.003 if n[0] in "ae" else 1e-5 for n in FREE])
    scale[0] = 0.01  # a2, mm
    cov = (a @ a.T / len(FREE)) * np.outer(scale, scale)
    held = {n: "held for the test" for n in PARAMETER_NAMES if n not in FREE}
    noise = NoiseModel.from_counts(
        (1 << 20,) * 5,
        repeatability_deg=(0.004, 0.005, 0.003, 0.006, 0.008),
        seating_hole_mm=SEAT,
        seating_cone_mm=SEAT,
    )
    return load_preset("paper-true").replace(
        covariance=CalibrationCovariance(FREE, cov, held, noise)
    )


def draw_tips(m: KinematicModel, q: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Tips (n, N, 3) of readings q (N, 5): one parameter draw per row, joints and seats each."""
    assert m.covariance is not None
    x = m.to_vector()
    draws = np.broadcast_to(x, (n, x.size)).copy()
    draws[:, m.covariance.index] += rng.multivariate_normal(
        np.zeros(len(FREE)), m.covariance.covariance, size=n
    )
    sd = m.covariance.noise.joint_sd_deg()
    out = np.empty((n, len(q), 3))
    for k, pose in enumerate(q):
        xs = draws.copy()
        xs[:, SLICE_E] += rng.normal(size=(n, 5)) * sd * x[SLICE_F]
        p, _ = kinematics_many(xs, pose[None, :], m.beta_deg)
        out[:, k] = p[:, 0] + SEAT * rng.normal(size=(n, 3))
    return out


def test_length_u_agrees_with_a_monte_carlo():
    rng = np.random.default_rng(3)
    m = calibrated(rng)
    placements = plan_placements(5, rng, heights_mm=(30.0, 80.0), wrist_flip="alternate")
    q0, q1 = VirtualArm(m, noise_deg=0.0).insert(placements, noise=False)
    u = length_expanded(m, Readings(q0), Readings(q1))
    assert u is not None
    n = 6000
    tips = draw_tips(m, np.concatenate([q0, q1]), n, rng)
    lengths = np.linalg.norm(tips[:, :5] - tips[:, 5:], axis=2)
    np.testing.assert_allclose(2.0 * lengths.std(axis=0), u, rtol=0.06)
    # a window's scatter over its samples adds s²/n to each joint's variance
    wider = length_expanded(m, Readings(q0, np.full((5, 5), 0.02), np.full(5, 4.0)), Readings(q1))
    assert wider is not None and np.all(wider > u)


def test_spat_u_agrees_with_a_monte_carlo():
    rng = np.random.default_rng(5)
    m = calibrated(rng)
    arm = VirtualArm(m, noise_deg=0.0)
    q = arm.articulations([300.0, 100.0, 30.0], 6, max_tilt_deg=25.0, noise=False)
    # tips a little apart (a bias of 0.1 mm along x each way), so that δ is not at its kink
    moved = m.replace(tip_mm=(m.tip_mm[0] + 0.1, m.tip_mm[1], m.tip_mm[2]))
    m_off = moved.replace(covariance=m.covariance)
    u = spat_expanded(m_off, [Readings(q)])
    assert u is not None
    n = 6000
    tips = draw_tips(m_off, q, n, rng)
    delta = np.linalg.norm(tips - tips.mean(axis=1, keepdims=True), axis=2)
    np.testing.assert_allclose(2.0 * delta.std(axis=0), u.deviations_mm[0], rtol=0.15)


def test_a_model_without_covariance_states_no_u():
    m = load_preset("paper-true")
    q = np.array([[35.0, 50.0, 330.0, 30.0, 160.0]] * 2)
    assert length_expanded(m, Readings(q[:1]), Readings(q[1:])) is None
    r = length_test(m, q[:1], q[1:], 40.05, mpe_mm=0.1)
    assert r.expanded_mm is None and r.passed is None  # guarded (the default) cannot decide
    assert length_test(m, q[:1], q[1:], 40.05, mpe_mm=41, rule=DecisionRule.SIMPLE).passed is True
    assert spat_test(m, {0: q}).expanded_mm is None


PASS, FAIL, INDET = Conformance.PASS, Conformance.FAIL, Conformance.INDETERMINATE


@pytest.mark.parametrize(
    ("rule", "figures", "u", "expected", "margin"),
    [
        (DecisionRule.SIMPLE, [0.1, 0.19], [0.05, 0.05], PASS, 0.01),
        (DecisionRule.SIMPLE, [0.1, 0.21], [0.05, 0.05], FAIL, -0.01),
        # 0.19 + 0.05 > 0.2 but 0.19 - 0.05 < 0.2: in the uncertainty zone
        (DecisionRule.GUARDED, [0.1, 0.19], [0.05, 0.05], INDET, -0.04),
        (DecisionRule.GUARDED, [0.1, 0.14], [0.05, 0.06], PASS, 0.0),
        # 0.26 - 0.05 > 0.2: out even less its U
        (DecisionRule.GUARDED, [0.1, 0.26], [0.05, 0.05], FAIL, -0.11),
        (DecisionRule.GUARDED, [0.1], None, None, None),
    ],
)
def test_decision_rules_by_hand(rule, figures, u, expected, margin):
    assert decide(figures, u, 0.2, rule) is expected
    got = margin_mm(figures, u, 0.2, rule)
    assert got == (None if margin is None else pytest.approx(margin, abs=1e-12))


def test_tests_combine_to_their_worst_outcome():
    assert worst([PASS, INDET, None]) is INDET
    assert worst([INDET, FAIL]) is FAIL
    assert worst([PASS, None]) is PASS
    assert worst([None]) is None
