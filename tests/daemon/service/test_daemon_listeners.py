"""The loop's listeners on their own: what each makes of readings, checked by hand."""

from __future__ import annotations

import pytest

from idcmm.daemon.messages import TipMessage
from idcmm.daemon.service.listeners import StreamCounters, TipPublisher, WallClock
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
