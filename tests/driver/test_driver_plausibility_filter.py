"""The plausibility filter alone: no port, no clock, numbers worked by hand.

One 0x23 packet is 16 bytes, 160 bits: 1.3889 ms at 115 200 baud. At 720°/s
(two turns a second) a 16384-count joint moves 2 × 16384 × 0.0013889 = 45.51
counts in that time, a 4096-count one 11.38; one count of rounding on top.
"""

from __future__ import annotations

import pytest

from idcmm.driver.plausibility import TIMER_WRAP_S, PlausibilityFilter
from idcmm.driver.stream import StreamSettings

CPR = (16384, 16384, 8192, 4096, 4096)
HEADER = 0xA3
WIRE_S = 160 / 115200
BASE = (1000, 2000, 3000, 500, 700, 8416)


def make() -> PlausibilityFilter:
    return PlausibilityFilter(CPR, supported_buttons=0x03, baudrate=115200)


def moved(d0: int = 0, d3: int = 0) -> tuple[int, ...]:
    c = list(BASE)
    c[0] = (c[0] + d0) & 0x3FFF
    c[3] = (c[3] + d3) & 0x3FFF
    return tuple(c)


def test_first_packet_is_the_reference() -> None:
    f = make()
    assert f.check(HEADER, 0, 100, BASE, 10.0) is None


@pytest.mark.parametrize(("d0", "ok"), [(46, True), (-46, True), (47, False), (-47, False)])
def test_spike_limit_of_a_16384_count_joint(d0: int, ok: bool) -> None:
    f = make()
    f.check(HEADER, 0, 100, BASE, 10.0)
    # the timer says one tick (1.11 ms) < the wire time: the wire time is the interval
    reason = f.check(HEADER, 0, 101, moved(d0=d0), 10.0 + WIRE_S)
    assert reason == (None if ok else "spike")  # 45.51 + 1 = 46.51


@pytest.mark.parametrize(("d3", "ok"), [(12, True), (13, False)])
def test_spike_limit_of_a_4096_count_joint(d3: int, ok: bool) -> None:
    f = make()
    f.check(HEADER, 0, 100, BASE, 10.0)
    assert f.check(HEADER, 0, 101, moved(d3=d3), 10.0 + WIRE_S) == (None if ok else "spike")


def test_a_longer_interval_allows_more_motion_and_counts_wrap() -> None:
    f = make()
    f.check(HEADER, 0, 100, moved(d0=16384 - 1000 - 10), 10.0)  # count 16374, near the wrap
    # 9 ticks = 10 ms: 2 × 16384 × 0.01 = 327.7 counts; 300 forward crosses 0
    assert f.check(HEADER, 0, 109, moved(d0=16384 - 1000 + 290), 10.01) is None


def test_timer_running_ahead_of_the_host_clock() -> None:
    f = make()
    f.check(HEADER, 0, 100, BASE, 10.0)
    # 19 ticks = 21.1 ms of device time in 1.0 ms of host time: more than 20 ms of slack
    assert f.check(HEADER, 0, 119, BASE, 10.001) == "timer"
    f2 = make()
    f2.check(HEADER, 0, 100, BASE, 10.0)
    assert f2.check(HEADER, 0, 118, BASE, 10.001) is None  # 20.0 ms: within


def test_a_quiet_stream_past_half_the_timer_wrap_uses_the_host_clock() -> None:
    f = make()
    f.check(HEADER, 0, 100, BASE, 10.0)
    later = 10.0 + TIMER_WRAP_S / 2 + 1.0  # ~10.1 s: 2 turns/s allows any count
    assert f.check(HEADER, 0, 105, moved(d0=8000), later) is None


def test_buttons_the_arm_lacks_and_framing() -> None:
    f = make()
    assert f.check(HEADER, 0x04, 100, BASE, 10.0) == "buttons"
    assert f.check(HEADER, 0x03, 101, BASE, 10.0 + WIRE_S) is None
    assert f.check(HEADER, 0, 102, BASE, 10.0 + 2 * WIRE_S, framed=False) == "framing"


def test_reset_forgets_the_reference() -> None:
    f = make()
    f.check(HEADER, 0, 100, BASE, 10.0)
    f.reset()
    assert f.check(HEADER, 0, 101, moved(d0=5000), 10.0 + WIRE_S) is None


def test_stream_settings_validate_and_name_their_command() -> None:
    assert StreamSettings().command == 0x23 and StreamSettings(timer=False).command == 0x03
    assert StreamSettings().fixed_rate and not StreamSettings(min_change_counts=5).fixed_rate
    with pytest.raises(ValueError, match="min_change_counts must be 0…65535"):
        StreamSettings(min_change_counts=70000)
    with pytest.raises(ValueError, match="delay_ms"):
        StreamSettings(delay_ms=-1)
    with pytest.raises(ValueError, match="max_joint_speed_dps"):
        PlausibilityFilter(CPR, supported_buttons=3, baudrate=115200, max_joint_speed_dps=0)
