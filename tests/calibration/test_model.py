"""The kinematic model against hand-worked poses and an independent 4×4 product."""

from __future__ import annotations

import math

import numpy as np
import pytest

from idcmm.calibration.model import N_PARAMETERS, PARAMETER_NAMES, Joint, KinematicModel
from idcmm.calibration.presets import load_preset


def planar(a=(1.0, 2.0, 3.0, 4.0, 5.0), d1=10.0, hz=7.0) -> KinematicModel:
    joints = tuple(Joint(a_mm=a[i], alpha_deg=0.0, d_mm=d1 if i == 0 else 0.0) for i in range(5))
    return KinematicModel(joints, (0.0, 0.0, hz), 40.0)


def dh_matrix(theta: float, alpha: float, a: float, d: float) -> np.ndarray:
    """Eq. 1 of the paper, written out as printed (radians)."""
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [ct, -ca * st, sa * st, a * ct],
            [st, ca * ct, -sa * ct, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def rot_y(beta: float) -> np.ndarray:
    c, s = math.cos(beta), math.sin(beta)
    return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])


def reference_tip_and_axis(model: KinematicModel, theta_deg) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. 2–4 and 11 by a plain product of 4×4 matrices: an independent path."""
    t = np.eye(4)
    for jt, th in zip(model.joints, theta_deg, strict=True):
        gamma = math.radians(jt.scale * th + jt.offset_deg)
        t = t @ dh_matrix(gamma, math.radians(jt.alpha_deg), jt.a_mm, jt.d_mm)
        t = t @ rot_y(math.radians(jt.beta_deg))
    p = t @ np.array([*model.tip_mm, 1.0])
    return p[:3], t[:3, 2]


def random_model(rng: np.random.Generator) -> KinematicModel:
    joints = tuple(
        Joint(
            a_mm=rng.uniform(-300, 300),
            alpha_deg=rng.uniform(-180, 360),
            d_mm=rng.uniform(-300, 300),
            offset_deg=rng.uniform(-5, 5),
            scale=rng.uniform(0.9, 1.1),
            beta_deg=rng.uniform(-3, 3),
        )
        for _ in range(5)
    )
    return KinematicModel(joints, tuple(rng.uniform(-150, 150, 3)), 40.0)


def test_parameter_names_are_the_papers_29_in_canonical_order():
    assert N_PARAMETERS == 29
    assert PARAMETER_NAMES[:5] == ("a1", "a2", "a3", "a4", "a5")
    assert PARAMETER_NAMES[5] == "alpha1" and PARAMETER_NAMES[10] == "d1"
    assert PARAMETER_NAMES[15] == "e1" and PARAMETER_NAMES[20] == "f1"
    assert PARAMETER_NAMES[25:] == ("hx", "hy", "hz", "D")


def test_all_angles_zero_planar_chain_by_hand():
    tip, axis = planar().tip_and_axis([0, 0, 0, 0, 0])
    np.testing.assert_allclose(tip, [[15.0, 0.0, 17.0]], atol=1e-12)
    np.testing.assert_allclose(axis, [[0.0, 0.0, 1.0]], atol=1e-15)


def test_base_joint_at_90_degrees_turns_the_whole_arm():
    tip, _ = planar().tip_and_axis([90, 0, 0, 0, 0])
    np.testing.assert_allclose(tip, [[0.0, 15.0, 17.0]], atol=1e-12)


def test_second_joint_at_90_degrees_bends_after_the_first_link():
    tip, _ = planar().tip_and_axis([0, 90, 0, 0, 0])
    np.testing.assert_allclose(tip, [[1.0, 14.0, 17.0]], atol=1e-12)


def test_twisted_chain_worked_on_paper():
    # alpha1 = 90 deg turns z2 onto -y of the base; a2 = 100 runs along x; the
    # stylus (hz = 10) then points along -y: tip (100, -10, 50), axis (0, -1, 0).
    joints = (
        Joint(a_mm=0.0, alpha_deg=90.0, d_mm=50.0),
        Joint(a_mm=100.0, alpha_deg=0.0, d_mm=0.0),
        *(Joint(a_mm=0.0, alpha_deg=0.0, d_mm=0.0) for _ in range(3)),
    )
    model = KinematicModel(joints, (0.0, 0.0, 10.0), 40.0)
    tip, axis = model.tip_and_axis([0, 0, 0, 0, 0])
    np.testing.assert_allclose(tip, [[100.0, -10.0, 50.0]], atol=1e-12)
    np.testing.assert_allclose(axis, [[0.0, -1.0, 0.0]], atol=1e-15)


def test_joint_correction_eq11_uses_scale_and_offset():
    # gamma = f * theta + e = 2 * 40 + 10 = 90 deg on the base joint.
    base = Joint(a_mm=1.0, alpha_deg=0.0, d_mm=10.0, offset_deg=10.0, scale=2.0)
    model = KinematicModel((base, *planar().joints[1:]), (0.0, 0.0, 7.0), 40.0)
    tip, _ = model.tip_and_axis([40, 0, 0, 0, 0])
    np.testing.assert_allclose(tip, [[0.0, 15.0, 17.0]], atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_batch_path_matches_independent_4x4_product(seed):
    rng = np.random.default_rng(seed)
    model = random_model(rng)
    q = rng.uniform(0, 360, (20, 5))
    tips, axes = model.tip_and_axis(q)
    for k in range(len(q)):
        p, z = reference_tip_and_axis(model, q[k])
        np.testing.assert_allclose(tips[k], p, atol=1e-9)
        np.testing.assert_allclose(axes[k], z, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(axes, axis=1), 1.0, atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_single_reading_fast_path_agrees_with_batch_path(seed):
    rng = np.random.default_rng(100 + seed)
    model = random_model(rng)
    for q in rng.uniform(0, 360, (50, 5)):
        tips, axes = model.tip_and_axis(q)
        tip, axis = model.tip_and_axis_one(tuple(q))
        np.testing.assert_allclose(tip, tips[0], rtol=0, atol=1e-12 * max(1.0, abs(tips).max()))
        np.testing.assert_allclose(axis, axes[0], rtol=0, atol=1e-12)


def test_axis_is_the_finite_difference_of_the_tip_along_hz():
    # Eq. 4: d p / d hz is the third column of T, i.e. the stylus axis of Eq. 3.
    model = load_preset("paper-true")
    q = np.random.default_rng(7).uniform(0, 360, (10, 5))
    h = 1e-3
    x = model.to_vector()
    up, dn = x.copy(), x.copy()
    up[27] += h
    dn[27] -= h
    pu, _ = KinematicModel.from_vector(up).tip_and_axis(q)
    pd, _ = KinematicModel.from_vector(dn).tip_and_axis(q)
    _, axes = model.tip_and_axis(q)
    np.testing.assert_allclose((pu - pd) / (2 * h), axes, atol=1e-9)


def test_vector_round_trip_keeps_every_parameter():
    model = random_model(np.random.default_rng(3))
    x = model.to_vector()
    assert x.shape == (29,)
    back = KinematicModel.from_vector(x, beta_deg=model.beta_deg)
    np.testing.assert_array_equal(back.to_vector(), x)
    assert back.beta_deg == model.beta_deg
    assert back.digest() == model.digest()


def test_shapes_are_checked_with_the_argument_named():
    model = planar()
    with pytest.raises(ValueError, match="joint_deg"):
        model.tip_and_axis(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="`x`"):
        KinematicModel.from_vector(np.zeros(28))


def test_model_refuses_non_positive_scale_and_non_finite_values():
    joints = planar().joints
    bad = (Joint(a_mm=1, alpha_deg=0, d_mm=0, scale=0.0), *joints[1:])
    with pytest.raises(ValueError, match="scale"):
        KinematicModel(bad, (0, 0, 1), 40.0)
    with pytest.raises(ValueError, match="finite"):
        KinematicModel(joints, (0, 0, float("nan")), 40.0)


def test_digest_changes_with_any_parameter_and_not_with_metadata():
    model = load_preset("paper-nominal")
    x = model.to_vector()
    x[7] += 1e-9
    assert KinematicModel.from_vector(x).digest() != model.digest()
    assert model.replace(provenance={"method": "x"}).digest() == model.digest()


def test_presets_hold_the_papers_tables():
    nominal, true = load_preset("paper-nominal"), load_preset("paper-true")
    assert nominal.joints[0].alpha_deg == 89.8956 and nominal.joints[3].d_mm == 235.102
    assert true.joints[1].scale == 1.009 and true.joints[3].offset_deg == 0.917
    assert true.tip_mm == (0.0008, 0.0012, 133.985)
    assert nominal.hole_distance_mm == true.hole_distance_mm == 40.05


def _preset_models() -> dict[str, KinematicModel]:
    from idcmm.calibration.sdk import model_from_dh05
    from idcmm.driver.params import DAN_3DX_BLOCK as b

    return {
        "paper": load_preset("paper-true"),
        "3dx": model_from_dh05(b.alpha_raw, b.a_mils, b.d_mils, b.beta_raw),
    }


@pytest.mark.parametrize("preset", ["paper", "3dx"])
def test_stylus_points_from_the_handle_to_the_tip_on_both_presets(preset):
    # The handle end of the stylus is the last joint's origin: the same chain with the
    # tip at the origin of the stylus frame. The published direction must point from
    # there to the tip, whatever the sign of hz (+134 mm paper, -134 mm on a 3DX).
    model = _preset_models()[preset]
    assert abs(model.tip_mm[2]) > 100.0
    q = np.random.default_rng(5).uniform(-90, 90, (40, 5))
    tip, stylus = model.tip_and_stylus(q)
    handle, _ = model.replace(tip_mm=(0.0, 0.0, 0.0)).tip_and_axis(q)
    along = (tip - handle) / np.linalg.norm(tip - handle, axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", along, stylus) > 0.99)
    np.testing.assert_allclose(np.linalg.norm(stylus, axis=1), 1.0, atol=1e-12)
    _, frame_z = model.tip_and_axis(q)
    np.testing.assert_allclose(stylus, frame_z * np.sign(model.tip_mm[2]), atol=1e-15)
    for i in range(len(q)):
        t1, s1 = model.tip_and_stylus_one(q[i].tolist())
        np.testing.assert_allclose(t1, tip[i], atol=1e-9)
        np.testing.assert_allclose(s1, stylus[i], atol=1e-12)


def test_the_two_presets_disagree_in_frame_axis_sign():
    # Guards the test above: were both presets' hz of one sign, it would not test the flip.
    signs = {name: m.stylus_sign for name, m in _preset_models().items()}
    assert signs == {"paper": 1.0, "3dx": -1.0}
