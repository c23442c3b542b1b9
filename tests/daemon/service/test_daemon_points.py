"""Pedal → point: the still samples around the press, hand-checkable numbers."""

from __future__ import annotations

import math

import pytest

from idcmm.daemon.service.points import PointDetector

AXIS = (0.0, 0.0, -1.0)


def _feed(det: PointDetector, samples):
    out = []
    for t, tip in samples:
        p = det.add(t, tip, AXIS)
        if p is not None:
            out.append(p)
    return out


def test_still_samples_mean_and_std_by_hand():
    # 100 Hz; x alternates 10.1 / 9.9 around 10, y and z constant.
    det = PointDetector(window_s=0.1, still_mm=0.5, min_samples=3)
    samples = [(i / 100, (10.0 + (0.1 if i % 2 else -0.1), 5.0, -2.0)) for i in range(100)]
    det.press(0.5, 1)
    (p,) = _feed(det, samples)
    # window [0.4, 0.6] holds samples 40..60 (21 of them, 10 odd): mean x = 10 - 0.1/21
    assert p.n == 21 and p.window == 21 and p.button == 1
    assert p.tip_mm[0] == pytest.approx(10.0 - 0.1 / 21, abs=1e-12)
    assert p.tip_mm[1:] == pytest.approx((5.0, -2.0), abs=1e-12)
    # sample std (ddof 1) of 11 × -0.1 and 10 × +0.1 about their mean
    m = -0.1 / 21
    var = (11 * (-0.1 - m) ** 2 + 10 * (0.1 - m) ** 2) / 20
    assert p.std_mm[0] == pytest.approx(math.sqrt(var), rel=1e-9)
    assert p.std_mm[1:] == pytest.approx((0.0, 0.0), abs=1e-12)
    assert p.axis == pytest.approx(AXIS)


def test_point_is_returned_only_after_the_window_closes():
    det = PointDetector(window_s=0.2, still_mm=0.5, min_samples=1)
    det.press(1.0, 0)
    assert det.add(1.1, (0, 0, 0), AXIS) is None
    assert det.add(1.19, (0, 0, 0), AXIS) is None
    p = det.add(1.21, (0, 0, 0), AXIS)
    assert p is not None and p.n == 2  # 1.21 lies outside [0.8, 1.2]


def test_a_twitch_is_left_out():
    det = PointDetector(window_s=0.1, still_mm=0.2, min_samples=3)
    samples = [(i / 100, (1.0, 2.0, 3.0)) for i in range(100)]
    samples[45] = (0.45, (4.0, 2.0, 3.0))  # the press jolts the arm for one sample
    det.press(0.5, 0)
    (p,) = _feed(det, samples)
    assert p.n == 20 and p.window == 21
    assert p.tip_mm == pytest.approx((1.0, 2.0, 3.0), abs=1e-12)


def test_a_moving_arm_gives_no_point():
    det = PointDetector(window_s=0.25, still_mm=0.25, min_samples=5)
    # 1 mm apart at 100 Hz: only the median sample lies within 0.25 mm of the median
    samples = [(i / 100, (i * 1.0, 0.0, 0.0)) for i in range(200)]
    det.press(1.0, 0)
    (p,) = _feed(det, samples)
    assert not p.still and p.n == 0 and p.window == 51


def test_two_presses_give_two_points_in_order():
    det = PointDetector(window_s=0.05, still_mm=0.5, min_samples=1)
    det.press(0.2, 0)
    det.press(0.6, 1)
    samples = [(i / 100, (0.0 if i < 40 else 5.0, 0.0, 0.0)) for i in range(100)]
    p1, p2 = _feed(det, samples)
    assert (p1.button, p1.tip_mm[0]) == (0, 0.0)
    assert (p2.button, p2.tip_mm[0]) == (1, 5.0)


def test_a_point_keeps_the_mean_joint_readings_of_its_still_samples_across_the_wrap():
    det = PointDetector(window_s=0.1, still_mm=0.5, min_samples=3)
    det.press(0.5, 0)
    out = []
    for i in range(100):
        q = (359.9 if i % 2 else 0.1, 10.0, 20.0, 30.0, 40.0 + (9.0 if i == 45 else 0.0))
        tip = (4.0, 0.0, 0.0) if i == 45 else (0.0, 0.0, 0.0)  # a twitch: left out
        p = det.add(i / 100, tip, AXIS, q)
        if p is not None:
            out.append(p)
    (p,) = out
    assert p.n == 20
    # samples 40..60 less 45: eleven at 0.1 and nine at 359.9 = -0.1, mean 0.01 (not 163.6)
    assert p.joint_deg[0] == pytest.approx(0.01, abs=1e-9)
    assert p.joint_deg[1:] == pytest.approx((10.0, 20.0, 30.0, 40.0), abs=1e-9)


def test_the_point_message_says_why_it_has_no_uncertainty_or_carries_it():
    import numpy as np

    from idcmm.calibration.model import PARAMETER_NAMES
    from idcmm.calibration.presets import load_preset
    from idcmm.calibration.solver.noise import NoiseModel
    from idcmm.calibration.uncertainty import (
        NO_COVARIANCE,
        CalibrationCovariance,
        point_uncertainty,
    )
    from idcmm.daemon.messages import PointMessage
    from idcmm.daemon.service.points import Point, uncertainty_fields

    q = (35.0, 50.0, 330.0, 30.0, 160.0)
    m = load_preset("paper-true")
    p = Point(1.0, 0, m.tip_and_stylus([q])[0][0], (0.003, 0.004, 0.0), AXIS, 25, 25, q)
    assert uncertainty_fields(m, Point(1.0, 0, (0, 0, 0), (0, 0, 0), AXIS, 1, 1)) == {}
    bare = uncertainty_fields(m, p)
    assert bare == {"joint_deg": list(q), "u_note": NO_COVARIANCE}

    free = ("a2", "d3", "hx", "hy", "hz")
    cov = np.diag([1e-4, 4e-4, 1e-4, 1e-4, 2e-4])
    held = {n: "held" for n in PARAMETER_NAMES if n not in free}
    noise = NoiseModel.from_counts((16384, 16384, 8192, 4096, 4096), repeatability_deg=(0.005,) * 5)
    m = m.replace(covariance=CalibrationCovariance(free, cov, held, noise))
    fields = uncertainty_fields(m, p)
    want = point_uncertainty(m, m.covariance, [q], samples=[25], scatter_mm=[0.005])
    assert fields["u_mm"] == pytest.approx(want.u_mm[0], abs=2e-6)
    assert np.array(fields["cov_mm2"]) == pytest.approx(want.covariance[0], rel=1e-5)
    msg = PointMessage(
        seq=1, t_ns=1, button=0, pedal="right", tip_mm=list(p.tip_mm),
        std_mm=list(p.std_mm), axis=list(AXIS), n=25, window_s=0.25, calibration="abc",
        **fields,
    )  # fmt: skip
    assert "u_note" not in msg.model_dump_json(exclude_none=True)
