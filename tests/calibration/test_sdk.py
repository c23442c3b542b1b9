"""calibration.sdk: the arm's DH0.5 block as a paper-convention model, against the sheet."""

from __future__ import annotations

import math

import numpy as np
import pytest

from idcmm.calibration.files import read_calibration, write_calibration
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.presets import load_preset
from idcmm.calibration.sdk import (
    dh05_from_model,
    model_from_dh05,
    sdk_tip_and_axis,
)

MM = 25.4
DAN = (
    [0, 16373, -7, 16357, -16382, -16372],
    [0, 960, 10256, 533, -401, 399],
    [8300, -878, -3, 9244, 320, -5274],
    3,
)
JAR = (
    [0, 16353, 28, 16354, -16403, -16371],
    [0, 957, 10252, 547, -400, 400],
    [8300, -876, -1, 9246, 320, -5276],
    -29,
)
DAN_COUNTS = [13903, 6238, 6868, 4098, 3193, 8416]
DAN_CPR = [16384, 16384, 8192, 4096, 4096]


def dan_joint_deg() -> list[float]:
    return [(c & (m - 1)) * 360.0 / m for c, m in zip(DAN_COUNTS, DAN_CPR, strict=False)]


def test_worked_example_joint_angles() -> None:
    assert dan_joint_deg() == pytest.approx(
        [305.4858, 137.0654, 301.8164, 0.1758, 280.6348], abs=1e-4
    )


def test_worked_example_tip_by_the_sdk_chain() -> None:
    q = np.deg2rad([*dan_joint_deg(), 0.0])
    tip, axis = sdk_tip_and_axis(*DAN, q)
    assert tip[0] == pytest.approx([54.197, -51.843, 212.200], abs=6e-4)
    assert tip[0] / MM == pytest.approx([2.1337, -2.0411, 8.3543], abs=6e-5)
    tip0, _ = sdk_tip_and_axis(*DAN[:3], 0, q)
    assert tip0[0] / MM == pytest.approx([2.1365, -2.0392, 8.3543], abs=6e-5)
    assert np.linalg.norm(axis[0]) == pytest.approx(1.0)


def test_worked_example_stylus_direction() -> None:
    # XYZ_FIXED angles of the sheet: roll/pitch/yaw 0.168 / 0.483 / -54.720 deg.
    # The stylus axis is the frame's z column: (T02, T12, T22) with T = Rz(yaw) Ry(pitch) Rx(roll).
    r, p, y = np.deg2rad([0.168, 0.483, -54.720])
    expected = np.array(
        [
            math.cos(y) * math.sin(p) * math.cos(r) + math.sin(y) * math.sin(r),
            math.sin(y) * math.sin(p) * math.cos(r) - math.cos(y) * math.sin(r),
            math.cos(p) * math.cos(r),
        ]
    )
    _, axis = sdk_tip_and_axis(*DAN, np.deg2rad([*dan_joint_deg(), 0.0]))
    assert axis[0] == pytest.approx(expected, abs=2e-5)


@pytest.mark.parametrize("block", [DAN, JAR], ids=["DAN", "JAR"])
def test_worked_example_through_the_paper_model(block: tuple) -> None:
    model = model_from_dh05(*block)
    q = dan_joint_deg()
    ref_tip, ref_axis = sdk_tip_and_axis(*block, np.deg2rad([*q, 0.0]))
    tip, axis = model.tip_and_axis(q)
    assert np.abs(tip - ref_tip).max() < 1e-9
    assert np.abs(axis - ref_axis).max() < 1e-12
    if block is DAN:
        assert tip[0] == pytest.approx([54.197, -51.843, 212.200], abs=6e-4)
    fast_tip, _ = model.tip_and_axis_one(q)
    assert fast_tip == pytest.approx(tuple(ref_tip[0]), abs=1e-9)


@pytest.mark.parametrize("block", [DAN, JAR], ids=["DAN", "JAR"])
def test_paper_model_reproduces_sdk_tip_for_any_angles(block: tuple) -> None:
    rng = np.random.default_rng(4)
    q = rng.uniform(-720.0, 720.0, size=(2000, 5))
    stylus_roll = rng.uniform(-np.pi, np.pi, size=(2000, 1))  # must not matter
    ref_tip, ref_axis = sdk_tip_and_axis(*block, np.hstack([np.deg2rad(q), stylus_roll]))
    tip, axis = model_from_dh05(*block).tip_and_axis(q)
    assert np.abs(tip - ref_tip).max() < 1e-6  # 1 nm, well under the 1 µm required
    assert np.abs(axis - ref_axis).max() < 1e-9


def test_sdk_chain_by_hand() -> None:
    # all alphas 0: a planar chain. A1 = 1000 mil, A2 = 2000 mil, D0 = 500, D5 = -100.
    block = ([0] * 6, [0, 1000, 2000, 0, 0, 0], [500, 0, 0, 0, 0, -100], 0)
    tip, axis = sdk_tip_and_axis(*block, [0.0] * 6)
    assert tip[0] == pytest.approx([3000 * 0.0254, 0.0, 400 * 0.0254])
    assert axis[0] == pytest.approx([0.0, 0.0, 1.0])
    # base turned 90 deg: the arm points along y
    tip, _ = sdk_tip_and_axis(*block, [math.pi / 2, 0, 0, 0, 0, 0])
    assert tip[0] == pytest.approx([0.0, 3000 * 0.0254, 400 * 0.0254], abs=1e-12)
    # alpha1 = +90 deg (raw 16384) tips link 2's z axis to -y
    block = ([0, 16384, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0], [0, 1000, 0, 0, 0, 0], 0)
    tip, axis = sdk_tip_and_axis(*block, [0.0] * 6)
    assert tip[0] == pytest.approx([0.0, -1000 * 0.0254, 0.0], abs=1e-12)
    assert axis[0] == pytest.approx([0.0, -1.0, 0.0], abs=1e-12)


def test_conversion_assigns_constants_to_the_papers_joints() -> None:
    m = model_from_dh05(*DAN)
    assert [j.a_mm for j in m.joints] == pytest.approx(
        [960 * 0.0254, 10256 * 0.0254, 533 * 0.0254, -401 * 0.0254, 399 * 0.0254]
    )
    assert [j.d_mm for j in m.joints] == pytest.approx(
        [8300 * 0.0254, -878 * 0.0254, -3 * 0.0254, 9244 * 0.0254, 320 * 0.0254]
    )
    assert m.joints[0].alpha_deg == pytest.approx(16373 / 32768 * 180)
    assert m.beta_deg == pytest.approx((0.0, 3 / 32768 * 180, 0.0, 0.0, 0.0))
    assert m.tip_mm == pytest.approx((0.0, 0.0, -5274 * 0.0254))
    assert m.provenance is not None and m.provenance["d_mils"] == DAN[2]


def test_ball_tip_is_0_242_inch_shorter() -> None:
    point = model_from_dh05(*DAN).tip_mm[2]
    ball = model_from_dh05(*DAN, tip="ball").tip_mm[2]
    assert abs(point) - abs(ball) == pytest.approx(0.242 * 25.4)


@pytest.mark.parametrize(("alpha0", "a0", "name"), [(5, 0, "alpha_raw"), (0, 12, "a_mils")])
def test_base_transform_is_refused_not_dropped(alpha0: int, a0: int, name: str) -> None:
    alpha, a, d, beta = DAN
    with pytest.raises(ValueError, match=rf"{name}\[0\] = {alpha0 or a0}"):
        model_from_dh05([alpha0, *alpha[1:]], [a0, *a[1:]], d, beta)


def test_wrong_lengths_and_tip_refused() -> None:
    with pytest.raises(ValueError, match="`alpha_raw` must have 6"):
        model_from_dh05([0] * 5, [0] * 6, [0] * 6)
    with pytest.raises(ValueError, match="`tip`"):
        model_from_dh05(*DAN, tip="needle")


def test_paper_table1_is_an_exact_dh05_block() -> None:
    alpha, a, d, beta = dh05_from_model(load_preset("paper-nominal"))
    assert alpha == [0, 16365, -206, 16399, -16403, -16368]
    assert d == [8300, -878, 3, 9256, 319, 5275]
    assert a[0] == 0 and beta == 0
    assert d[5] * 0.0254 == pytest.approx(133.985)


def test_block_round_trips_exactly() -> None:
    for block in (DAN, JAR):
        assert dh05_from_model(model_from_dh05(*block)) == (block[0], block[1], block[2], block[3])


def test_paper_model_round_trip_within_rounding() -> None:
    nominal = load_preset("paper-nominal")
    back = model_from_dh05(*dh05_from_model(nominal))
    q = np.random.default_rng(1).uniform(0, 360, size=(200, 5))
    # a_i lose at most half a mil each, alpha_i half a raw step: tips agree to ~0.1 mm
    diff = np.abs(back.tip_and_axis(q)[0] - nominal.tip_and_axis(q)[0]).max()
    assert diff < 0.1


def test_models_the_block_cannot_hold_are_refused() -> None:
    nominal = load_preset("paper-nominal")
    v = nominal.to_vector()
    v[15] = 0.5  # e1
    with pytest.raises(ValueError, match=r"joint 1 has offset_deg=0\.5"):
        dh05_from_model(KinematicModel.from_vector(v))
    v = nominal.to_vector()
    v[25] = 1.0  # hx
    with pytest.raises(ValueError, match=r"hx=1\.0"):
        dh05_from_model(KinematicModel.from_vector(v))
    with pytest.raises(ValueError, match="joint 3 has beta_deg"):
        dh05_from_model(KinematicModel.from_vector(nominal.to_vector(), beta_deg=[0, 0, 0.1, 0, 0]))


def test_nominal_model_saves_as_a_calibration_file(tmp_path) -> None:
    m = model_from_dh05(*DAN, arm={"product": "MicroScribe3D", "model": "DX", "serial": "40937"})
    path = tmp_path / "nominal.json"
    write_calibration(m, path)
    back = read_calibration(path)
    assert back.digest() == m.digest()
    assert back.beta_deg[1] == pytest.approx(3 / 32768 * 180)
