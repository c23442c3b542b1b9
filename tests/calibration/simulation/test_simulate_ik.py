"""The simulator's inverse kinematics and the inverse of Eq. 11, against independent answers."""

from __future__ import annotations

import numpy as np
import pytest

from idcmm.calibration.ik import (
    IKMiss,
    branch_of,
    gamma_from_readings,
    reading_from_gamma_one,
    readings_from_gamma,
    solve_branch,
    wrap180,
    wrap_clearance,
)
from idcmm.calibration.model import Joint, KinematicModel
from idcmm.calibration.presets import load_preset
from idcmm.calibration.simulation.virtual_arm import VirtualArm


@pytest.fixture(scope="module")
def truth() -> KinematicModel:
    return load_preset("paper-true")


def _model_with(offsets: list[float], scales: list[float]) -> KinematicModel:
    joints = tuple(
        Joint(a_mm=10.0, alpha_deg=90.0, d_mm=5.0, offset_deg=e, scale=f)
        for e, f in zip(offsets, scales, strict=True)
    )
    return KinematicModel(joints, (0.0, 0.0, 100.0), 40.05)


def test_readings_invert_eq11_hand_worked() -> None:
    # e = 10, f = 0.5: γ = 100 needs θ = (100 − 10) / 0.5 = 180.
    # e = −20, f = 2: γ = 30 fits θ = 25 and θ = 205; the smaller is returned.
    # e = 0, f = 1: γ = −90 is the reading 270.
    # e = 350, f = 1: γ = 10 is (10 − 350) mod 360 = 20.
    # e = 0.5, f = 0.999: γ = 359.9 is (359.4) / 0.999 = 359.7597...
    m = _model_with([10.0, -20.0, 0.0, 350.0, 0.5], [0.5, 2.0, 1.0, 1.0, 0.999])
    theta = readings_from_gamma(m, [100.0, 30.0, -90.0, 10.0, 359.9])
    np.testing.assert_allclose(theta[0], [180.0, 25.0, 270.0, 20.0, 359.4 / 0.999], atol=1e-12)


def test_readings_in_range_and_exact_for_paper_arm(truth: KinematicModel) -> None:
    rng = np.random.default_rng(5)
    gamma = rng.uniform(-180.0, 180.0, (5000, 5))
    gamma = gamma[wrap_clearance(truth, gamma) > 0]  # outside the gaps of f < 1 joints
    theta = readings_from_gamma(truth, gamma)
    assert np.all((theta >= 0) & (theta < 360))
    back = gamma_from_readings(truth, theta)
    assert np.max(np.abs(wrap180(back - gamma))) < 1e-9
    # The plain-Python path agrees where no clamping is needed.
    e = [j.offset_deg for j in truth.joints]
    f = [j.scale for j in truth.joints]
    for g, t in zip(gamma[:50], theta[:50], strict=True):
        np.testing.assert_allclose(reading_from_gamma_one(e, f, g.tolist()), t, atol=1e-12)


def test_reading_gap_is_refused_and_clamped_in_the_joint_source_path() -> None:
    # f = 0.5 covers γ − e in [0, 180) only; γ − e = 270 has no reading in [0, 360).
    m = _model_with([0.0] * 5, [0.5, 1.0, 1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="row 0 joint 1"):
        readings_from_gamma(m, [270.0, 0.0, 0.0, 0.0, 0.0])
    # 270 / 0.5 = 540: 180 past the wrap, 180 short of 720: ties go to 0.
    assert reading_from_gamma_one([0.0] * 5, [0.5, 1, 1, 1, 1], [300.0, 0, 0, 0, 0])[0] > 359.9
    assert reading_from_gamma_one([0.0] * 5, [0.5, 1, 1, 1, 1], [200.0, 0, 0, 0, 0])[0] == 0.0


def _random_poses(rng: np.random.Generator, n: int, flipped: bool) -> np.ndarray:
    """True joint angles on one branch, in the region the arm is used in."""
    g = np.column_stack(
        (
            rng.uniform(-60, 60, n),
            rng.uniform(25, 60, n),
            rng.uniform(-60, 30, n),
            rng.uniform(-40, 40, n) + (180.0 if flipped else 0.0),
            rng.uniform(100, 160, n) * (-1.0 if flipped else 1.0),
        )
    )
    return wrap180(g)


@pytest.mark.parametrize("flipped", [False, True])
def test_ik_recovers_the_pose_that_made_the_target(truth: KinematicModel, flipped: bool) -> None:
    """FK of known γ gives a tip and an axis; IK on that branch must return that γ."""
    rng = np.random.default_rng(11 + flipped)
    gamma = _random_poses(rng, 400, flipped)
    e = np.array([j.offset_deg for j in truth.joints])
    f = np.array([j.scale for j in truth.joints])
    tips, axes = truth.tip_and_axis((gamma - e) / f)  # Eq. 11 undone exactly, no wrap involved
    arm = VirtualArm(truth, noise_deg=0.0)
    got = arm.solve_ik(tips, axes, wrist_flipped=flipped)
    assert np.max(np.abs(wrap180(got - gamma))) < 1e-6
    up, wrist = branch_of(got)
    assert up.all() and (wrist == flipped).all()
    # FK of the answer hits the target.
    tip2, axis2 = truth.tip_and_axis((got - e) / f)
    assert np.max(np.linalg.norm(tip2 - tips, axis=1)) < 1e-9
    assert np.max(np.linalg.norm(axis2 - axes, axis=1)) < 1e-9


def test_ik_from_an_explicit_seed(truth: KinematicModel) -> None:
    arm = VirtualArm(truth, noise_deg=0.0)
    gamma = np.array([[10.0, 45.0, -30.0, 5.0, 150.0]])
    tip, axis = truth.tip_and_axis(readings_from_gamma(truth, gamma))
    got = arm.solve_ik(tip, axis, seed_gamma_deg=np.add(gamma, [2.0, -3.0, 2.0, 4.0, -3.0]))
    np.testing.assert_allclose(got, gamma, atol=1e-6)


def test_ik_names_unreachable_rows(truth: KinematicModel) -> None:
    arm = VirtualArm(truth, noise_deg=0.0)
    points = np.array([[300.0, 0.0, 30.0], [2000.0, 0.0, 30.0], [300.0, 50.0, 30.0]])
    with pytest.raises(ValueError, match=r"row 1 \(no convergence\)") as info:
        arm.solve_ik(points, [0.0, 0.0, -1.0])
    assert "row 0" not in str(info.value) and "row 2" not in str(info.value)
    with pytest.raises(ValueError, match="non-zero"):
        arm.solve_ik(points, [0.0, 0.0, 0.0])


def test_ik_solves_a_large_batch_in_one_call(truth: KinematicModel) -> None:
    """2000 vertical-stylus targets over the plate, one vectorised call (speed: bench/)."""
    rng = np.random.default_rng(3)
    r = rng.uniform(230, 390, 2000)
    az = np.deg2rad(rng.uniform(-55, 55, 2000))
    pts = np.column_stack((r * np.cos(az), r * np.sin(az), np.full(2000, 30.0)))
    arm = VirtualArm(truth, noise_deg=0.0)
    gamma = arm.solve_ik(pts, [0.0, 0.0, -1.0])
    e = np.array([j.offset_deg for j in truth.joints])
    f = np.array([j.scale for j in truth.joints])
    tips, axes = truth.tip_and_axis((gamma - e) / f)
    assert np.max(np.abs(tips - pts)) < 1e-9
    assert np.max(np.abs(axes - [0.0, 0.0, -1.0])) < 1e-9


def test_solve_branch_says_why_a_row_missed(truth: KinematicModel) -> None:
    """Each miss has its kind: a row seeded at a known pose converges back to it, so
    asking for the other wrist posture there is that miss, and a target 2 m away
    never converges."""
    gamma = np.array([[10.0, 45.0, -30.0, 5.0, 150.0], [10.0, 45.0, -30.0, 5.0, 150.0]])
    tip, axis = truth.tip_and_axis(readings_from_gamma(truth, gamma))
    elbow_up, wrist = branch_of(gamma)
    assert elbow_up.all()
    flipped = np.array([wrist[0], not wrist[1]])
    _, ok, reasons = solve_branch(truth, tip, axis, flipped, seed_gamma_deg=gamma[0])
    assert ok.tolist() == [True, False]
    assert reasons == [IKMiss.NONE, IKMiss.OTHER_WRIST_BRANCH]
    assert all(isinstance(r, IKMiss) for r in reasons)  # kinds, not free text
    far = np.array([[2000.0, 0.0, 30.0]])
    _, ok, reasons = solve_branch(truth, far, axis[:1], flipped[:1], seed_gamma_deg=gamma[0])
    assert not ok[0] and reasons == [IKMiss.NO_CONVERGENCE]
    assert str(IKMiss.NO_CONVERGENCE) == "no convergence"  # what a report prints
