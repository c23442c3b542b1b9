"""The loop's listeners on their own: what each makes of readings, checked by hand."""

from __future__ import annotations

import numpy as np
import pytest

from idcmm.calibration.model import PARAMETER_NAMES, KinematicModel
from idcmm.calibration.presets import load_preset
from idcmm.calibration.solver.noise import NoiseModel
from idcmm.calibration.uncertainty import NO_COVARIANCE, CalibrationCovariance, point_uncertainty
from idcmm.daemon.messages import TipMessage
from idcmm.daemon.service.listeners import (
    StreamCounters,
    TipPublisher,
    UncertainTipPublisher,
    WallClock,
)
from idcmm.daemon.service.points import tip_uncertainty_note
from idcmm.driver.arm import JointReading

TIP = (100.0, -20.5, 300.25)
AXIS = (0.0, 0.6, -0.8)


def _reading(seq: int, t: float) -> JointReading:
    return JointReading(seq, t, seq % 16384, (0,) * 6, (1.0, 2.0, 3.0, 4.0, 5.0), 1)


def test_tip_publisher_formats_each_reading_once_and_reports_the_first():
    out: list[bytes] = []
    firsts: list[int] = []
    clock = WallClock()
    clock.offset = 1_700_000_000.0  # wall = monotonic + offset, fixed for the check
    pub = TipPublisher(out.append, clock, on_first=lambda: firsts.append(len(out)))
    pub.on_calibration("abc")
    for i in range(1, 4):
        pub.on_tip(_reading(i, 10.0 + i), TIP, AXIS)
    assert firsts == [1]  # once, after the first put
    msgs = [TipMessage.model_validate_json(b) for b in out]
    assert [m.seq for m in msgs] == [1, 2, 3]
    assert msgs[1].t_ns == 1_700_000_012_000_000_000
    assert msgs[0].tip_mm == list(TIP) and msgs[0].axis == list(AXIS)
    assert msgs[0].buttons == 1 and msgs[0].calibration == "abc" and msgs[0].t_device == 1
    pub.on_calibration("def")  # a swap applies from the next reading on
    pub.on_tip(_reading(4, 14.0), TIP, AXIS)
    assert TipMessage.model_validate_json(out[-1]).calibration == "def"


def test_counters_count_every_reading_and_measure_the_rate_over_half_a_second_or_more():
    c = StreamCounters(now=100.0)
    for i in range(300):
        c.on_tip(_reading(i + 1, 100.0 + i / 720), TIP, AXIS)
    assert c.packets == 300
    assert c.update_rate(100.2) == 0.0  # too short a window: the rate stands
    assert c.update_rate(100.6) == pytest.approx(300 / 0.6)
    for i in range(72):
        c.on_tip(_reading(301 + i, 100.6 + i / 720), TIP, AXIS)
    assert c.update_rate(101.6) == pytest.approx(72 / 1.0)


def test_wall_clock_offset_lies_between_two_independent_readings_of_the_clocks():
    import time

    before = time.time() - time.monotonic()
    clock = WallClock()
    after = time.time() - time.monotonic()
    # each independent reading is off by at most the gap between its two calls (µs), so
    # the offset lies within a millisecond of both; a sign error would be ~2 × 1.7e9 s off
    assert abs(clock.offset - before) < 1e-3 and abs(clock.offset - after) < 1e-3
    t = time.monotonic()
    assert abs(clock.ns(t) / 1e9 - time.time()) < 1e-2


def _with_covariance() -> KinematicModel:
    free = ("a2", "d3", "e4", "hx", "hy", "hz")
    cov = np.diag([1e-4, 4e-4, 1e-6, 1e-4, 1e-4, 2e-4])
    held = {n: "held" for n in PARAMETER_NAMES if n not in free}
    noise = NoiseModel.from_counts((16384, 16384, 8192, 4096, 4096), repeatability_deg=(0.005,) * 5)
    return load_preset("paper-true").replace(
        covariance=CalibrationCovariance(free, cov, held, noise)
    )


def _pose(seq: int, t: float) -> JointReading:
    q = (35.0 + seq, 50.0, 330.0 - seq, 30.0, 160.0)  # a pose that moves: u changes with it
    return JointReading(seq, t, seq, (0,) * 6, q, 0)


def test_tips_carry_the_u_of_their_pose_recomputed_at_the_set_rate():
    model = _with_covariance()
    out: list[bytes] = []
    pub = UncertainTipPublisher(out.append, WallClock(), uncertainty_hz=10, model=lambda: model)
    pub.on_calibration(model.digest())
    readings = [_pose(i, 100.0 + 0.04 * i) for i in range(8)]  # 25 Hz: u anew every 0.1 s
    for r in readings:
        pub.on_tip(r, TIP, AXIS)
    msgs = [TipMessage.model_validate_json(b) for b in out]
    u = point_uncertainty(model, model.covariance, [r.joint_deg for r in readings]).u_mm
    # recomputed at t = 100.00, 100.12, 100.24 (the first reading at least 0.1 s on)
    for i, m in enumerate(msgs):
        at = {0: 0, 1: 0, 2: 0, 3: 3, 4: 3, 5: 3, 6: 6, 7: 6}[i]
        np.testing.assert_allclose(m.u_mm, u[at], atol=1e-6)
    assert np.abs(u[3] - u[0]).max() > 1e-5  # the poses do differ in u
    # a new calibration takes its own u from the next reading on
    pub.on_calibration("other")
    pub.on_tip(_pose(8, 100.33), TIP, AXIS)
    want = point_uncertainty(model, model.covariance, [_pose(8, 0.0).joint_deg]).u_mm[0]
    np.testing.assert_allclose(TipMessage.model_validate_json(out[-1]).u_mm, want, atol=1e-6)


def test_without_covariance_tips_go_out_without_u_and_the_status_says_why():
    bare = load_preset("paper-true")
    out: list[bytes] = []
    pub = UncertainTipPublisher(out.append, WallClock(), uncertainty_hz=5, model=lambda: bare)
    pub.on_calibration(bare.digest())
    pub.on_tip(_pose(1, 1.0), TIP, AXIS)
    assert TipMessage.model_validate_json(out[0]).u_mm is None
    assert NO_COVARIANCE in tip_uncertainty_note(5, bare)
    assert "every 0.2 s" in tip_uncertainty_note(5, _with_covariance())
    off = tip_uncertainty_note(0, _with_covariance())
    assert "--tip-uncertainty HZ" in off and "pedal points" in off
    with pytest.raises(ValueError, match="positive"):
        UncertainTipPublisher(out.append, WallClock(), uncertainty_hz=0, model=lambda: bare)
