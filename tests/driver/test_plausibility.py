"""The plausibility filter alone: no port, no clock, numbers worked by hand.

One 0x23 packet is 16 bytes, 160 bits: 1.3889 ms at 115 200 baud. At 720°/s
(two turns a second) a 16384-count joint moves 2 × 16384 × 0.0013889 = 45.51
counts in that time, a 4096-count one 11.38; one count of rounding on top.
"""

from __future__ import annotations

import pytest

from idcmm.driver.plausibility import TIMER_SLACK_S, TIMER_WRAP_S, PlausibilityFilter
from idcmm.driver.stream import StreamSettings

CPR = (16384, 16384, 8192, 4096, 4096)
HEADER = 0xA3
WIRE_S = 160 / 115200
BASE = (1000, 2000, 3000, 500, 700, 8416)


def make() -> PlausibilityFilter:
    return PlausibilityFilter(CPR, supported_buttons=0x03, baudrate=115200)


def at_rest(
    f: PlausibilityFilter, packets: list[tuple[int, float]], counts: tuple[int, ...] = BASE
) -> list[str | None]:
    """The filter's verdicts on packets ``(timer, host time)`` of an arm at rest."""
    return [f.check(HEADER, 0, timer & 0x3FFF, counts, t) for timer, t in packets]


def every(seconds: float, n: int, timer0: int = 64) -> list[tuple[int, float]]:
    """``n`` packets ``seconds`` apart (a whole number of ticks), each read on arrival.

    Every one's offset (host less device time) is 10 - timer0/900 s: the line's
    transit is in the 10 s start.
    """
    ticks = round(seconds * 900)
    return [(timer0 + k * ticks, 10.0 + k * seconds) for k in range(n)]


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


def test_a_packet_read_late_costs_nothing() -> None:
    # a change-triggered stream, a packet every 30 ms (27 ticks): packet 2 is read 30 ms
    # late, with packet 3. Its offset is 30 ms above the others', which all agree
    packets = every(0.03, 6)
    packets[2] = (packets[2][0], packets[3][1])
    assert at_rest(make(), packets) == [None] * 6
    # (compared with packet 2, packet 3's timer ran 30 ms in no host time: the rule
    # before, previous packet against this one, refused it)


def test_a_starved_reader_s_burst_costs_nothing() -> None:
    # 720 packets/s (timer 1.25 ticks a packet); packets 10-49 are read in one go when the
    # last of them arrives (54 ms late for packet 10): each one's offset is lower than the
    # one before, down to the on-time one, and the reference follows them down
    packets = [(100 + k * 900 // 720, 10.0 + k / 720) for k in range(80)]
    for k in range(10, 49):
        packets[k] = (packets[k][0], packets[49][1])
    assert at_rest(make(), packets) == [None] * 80


def test_a_timer_bit_5_flipped_forward_costs_that_packet_only() -> None:
    packets = every(0.01, 7)  # timers 64, 73, 82, 91, ...: 10 ms apart
    packets[3] = (91 ^ 0x20, packets[3][1])  # 123: 32 ticks (35.6 ms) ahead, > 20 ms
    assert at_rest(make(), packets) == [None, None, None, "timer", None, None, None]
    # 16 ticks (17.8 ms, bit 4) ahead is within the slack: accepted, and the genuine
    # packets after it, behind it, are not taken for a timer gone back (they are counted
    # from the earlier of the two packets before them)
    packets[3] = (91 + 16, packets[3][1])
    assert at_rest(make(), packets) == [None] * 7
    # nor does it lower the reference: a timer 32 ticks ahead two packets later still shows
    assert at_rest(make(), [*packets[:5], (109 + 32, packets[5][1]), packets[6]]) == [
        *[None] * 5,
        "timer",
        None,
    ]
    # bit 4 flipped back (75) lands behind packet 2 but after packet 1: it reads as read
    # 17.8 ms late, which it may have been. Bits 0-4 are within the slack either way.
    packets[3] = (91 ^ 0x10, packets[3][1])
    assert at_rest(make(), packets) == [None] * 7


def test_a_timer_flipped_backwards_reads_as_a_wrap_ahead() -> None:
    packets = every(0.01, 7)
    packets[4] = (100 ^ 0x20, packets[4][1])  # 100 has bit 5 set: 68, 23 ticks before 91
    # (68 - 82) mod 16384 = 16370 ticks after packet 2 (the earlier of the two before it,
    # which the timer is counted from): 18.2 s ahead
    assert at_rest(make(), packets) == [None, None, None, None, "timer", None, None]


@pytest.mark.parametrize("bit", range(14))
def test_timer_flips_at_720_packets_a_second(bit: int) -> None:
    # 720/s: 1.25 ticks a packet, so packet 20's timer is 0x3FFF (every bit set) and
    # packet 21's is 0 after the wrap (every bit clear)
    packets = [((0x3FFF - 25 + k * 900 // 720) & 0x3FFF, 10.0 + k / 720) for k in range(24)]
    assert (packets[20][0], packets[21][0]) == (0x3FFF, 0)
    assert at_rest(make(), packets) == [None] * 24
    # back: 0x3FFF less 2**bit; from bit 2 (4 ticks) on that is behind packet 18 (2 packets,
    # 3 ticks before), which the timer is counted from: ~18 s ahead. Forward: 0 plus 2**bit,
    # more than the 20 ms slack (18 ticks) from bit 5 (32 ticks) on.
    back = [*packets[:20], (0x3FFF ^ 1 << bit, packets[20][1]), *packets[21:]]
    ahead = [*packets[:21], (1 << bit, packets[21][1]), *packets[22:]]
    expected = [None] * 24
    expected[20] = "timer" if bit >= 2 else None
    assert at_rest(make(), back) == expected
    expected = [None] * 24
    expected[21] = "timer" if bit >= 5 else None
    assert at_rest(make(), ahead) == expected


def test_two_refused_packets_that_disagree_keep_the_reference() -> None:
    packets = every(0.01, 7)
    packets[3] = (91 + 32, packets[3][1])  # 35.6 ms ahead
    packets[4] = (100 + 64, packets[4][1])  # 71.1 ms ahead: 35.6 ms off the one before
    assert at_rest(make(), packets) == [None, None, None, "timer", "timer", None, None]


def test_a_late_first_packet_costs_one_then_the_reference_moves() -> None:
    # change-triggered, 30 ms apart: the first packet is read 25 ms late, its offset the
    # reference; the on-time packets after it are 25 ms below it. The second of them,
    # agreeing with the first, makes the reference theirs.
    packets = every(0.03, 6)
    packets[0] = (packets[0][0], packets[0][1] + 0.025)
    f = make()
    assert at_rest(f, packets) == [None, "timer", None, None, None, None]
    # and the new reference refuses a flip as before
    assert at_rest(f, [(64 + 6 * 27 + 32, 10.18)]) == ["timer"]
    # 720/s: late by 40 ms, the first packet is read with the 28 after it, which bring
    # the reference down to the on-time one: nothing lost
    packets = [(100 + k * 900 // 720, 10.0 + k / 720) for k in range(60)]
    for k in range(29):
        packets[k] = (packets[k][0], packets[29][1])
    assert at_rest(make(), packets) == [None] * 60


@pytest.mark.parametrize("ppm", [200, -200, 500, -500])
def test_the_reference_follows_a_drifting_device_clock(ppm: int) -> None:
    # a minute at 720/s, the device's crystal off by ``ppm`` (a crystal's is ~100 ppm;
    # 500 ppm drifts 30 ms in the minute, more than the slack). Every 50th packet the
    # host reads late, a burst of 8. The timer wraps three times.
    n = 60 * 720
    rate = 900.0 * (1 + ppm * 1e-6)
    packets = [(100 + int(k / 720 * rate), 10.0 + k / 720) for k in range(n)]
    for k in range(0, n - 8, 50):
        for j in range(k, k + 7):
            packets[j] = (packets[j][0], packets[k + 7][1])
    f = make()
    assert set(at_rest(f, packets)) == {None}
    # then a timer 24 ticks (26.7 ms) ahead of the device's is refused: the reference is
    # the offset of the last second, not of the minute before (30 ms lower at -500 ppm)
    timer, t = 100 + int(n / 720 * rate), 10.0 + n / 720
    assert at_rest(f, [(timer + 24, t), (timer + 2, t + 0.0014)]) == ["timer", None]


def test_a_quiet_stream_past_half_the_timer_wrap_uses_the_host_clock() -> None:
    f = make()
    f.check(HEADER, 0, 100, BASE, 10.0)
    later = 10.0 + TIMER_WRAP_S / 2 + 1.0  # ~10.1 s: 2 turns/s allows any count
    assert f.check(HEADER, 0, 105, moved(d0=8000), later) is None
    # the timer reference starts again there: 9 ticks a 10 ms, then one 32 ticks ahead
    after = [(105 + 9 * k, later + 0.01 * k) for k in range(1, 5)]
    after[2] = (after[2][0] + 32, after[2][1])
    assert at_rest(f, after, moved(d0=8000)) == [None, None, "timer", None]


def test_the_successor_of_a_refused_timer_counts_time_from_the_last_accepted() -> None:
    # 10 ms apart; packet 3's timer is 32 ticks ahead. When it was sent is unknown, so
    # packet 4 may have moved from it as far as 20 ms allow (since packet 2):
    # 2 × 16384 × 0.02 + 1 = 656.4 counts; 10 ms would allow 328.7
    for d0, ok in ((656, True), (657, False)):
        f = make()
        packets = every(0.01, 5)
        for timer, t in packets[:3]:
            assert f.check(HEADER, 0, timer, BASE, t) is None
        assert f.check(HEADER, 0, 91 + 32, BASE, packets[3][1]) == "timer"
        assert f.check(HEADER, 0, 100, moved(d0=d0), packets[4][1]) == (None if ok else "spike")


def test_a_timer_ahead_hidden_by_a_late_read_does_not_loosen_the_spike_check() -> None:
    # on time, 10 ms apart, offset 9.928889 s; then packets 3-6 are read together at
    # 10.06, packet 4 (sent at 10.04, 20 ms late) with its timer 32 ticks ahead: offset
    # 10.06 - (100 + 32)/900 = 9.913333, within 20 ms of the reference, accepted
    packets = every(0.01, 7)
    packets[3:7] = [(timer, 10.06) for timer, _ in packets[3:7]]
    packets[4] = (100 + 32, 10.06)
    f = make()
    assert at_rest(f, packets[:4]) == [None] * 4
    # the timer says 41 ticks (45.6 ms) since packet 3, the host 0 s: the joint may move
    # what 20 ms (the slack) allow, 2 × 16384 × 0.02 + 1 = 656.4 counts, not 1494
    assert f.check(HEADER, 0, 100 + 32, moved(d0=657), 10.06) == "spike"
    f = make()
    at_rest(f, packets[:4])
    assert f.check(HEADER, 0, 100 + 32, moved(d0=656), 10.06) is None


def _read_together(f: PlausibilityFilter, packets: list[tuple[int, float]]) -> list[str | None]:
    """Verdicts with the look-ahead: each packet told the timer of the next one of its read."""
    out = []
    for k, (timer, t) in enumerate(packets):
        nxt = packets[k + 1] if k + 1 < len(packets) else None
        after = nxt[0] & 0x3FFF if nxt is not None and nxt[1] == t else None
        out.append(f.check(HEADER, 0, timer & 0x3FFF, BASE, t, True, after))
    return out


def test_the_look_ahead_refuses_a_forward_flip_hidden_by_a_late_read() -> None:
    # the late read of the test before: packets 3-6 (timers 91, 100, 109, 118) read
    # together at 10.06, packet 4's timer 32 ticks ahead (132). The floor passes it (its
    # offset is 15.6 ms below the reference, within the slack); its successor in the same
    # read says 109: 132 is 23 ticks (25.6 ms) after the packet sent after it, more than
    # the slack's 18 ticks, and 109 lies 18 ticks past the last accepted (91), within two
    # of the stream's steps (2 × 9), no host time and the slack (18): believed. Refused.
    packets = every(0.01, 7)
    packets[3:7] = [(timer, 10.06) for timer, _ in packets[3:7]]
    packets[4] = (100 + 32, 10.06)
    assert _read_together(make(), packets) == [None, None, None, None, "timer", None, None]
    # the last of its read has no successor to be told: the floor alone judges it. It is
    # the packet of its read that arrived last, so the least late: here on time (sent at
    # 10.06), offset 10.06 - 150/900 = 9.8933, 35.6 ms below the reference: refused
    packets[6] = (118 + 32, 10.06)
    assert _read_together(make(), packets)[6] == "timer"
    # the blind spot left: the last of a read that is itself late (30 ms) hides the flip
    packets[6] = (118 + 32, 10.09)
    assert _read_together(make(), packets)[6] is None
    # bit 4 (16 ticks): 116 is 7 ticks after 109, within the slack: accepted
    packets = every(0.01, 7)
    packets[3:7] = [(timer, 10.06) for timer, _ in packets[3:7]]
    packets[4] = (100 + 16, 10.06)
    assert _read_together(make(), packets) == [None] * 7


def test_the_look_ahead_costs_no_genuine_packet_at_a_device_pause_or_a_flip_back() -> None:
    # a device pause of 60 ms before packet 4 (timer 100 + 54 = 154), read in one burst
    # with the packets after it: each is after the one before, nothing refused
    packets = every(0.01, 7)
    packets = [*packets[:4], *[(timer + 54, t + 0.06) for timer, t in packets[4:]]]
    packets[3:7] = [(timer, 10.12) for timer, _ in packets[3:7]]
    assert _read_together(make(), packets) == [None] * 7
    # packet 5's timer flipped back 32 ticks (109 - 32 = 77): behind the last accepted
    # (91), it unwraps 16 000 ticks ahead, so packet 4 is not taken for the damaged one;
    # packet 5 itself is refused by the floor (it reads as ~18 s ahead)
    packets = every(0.01, 7)
    packets[3:7] = [(timer, 10.06) for timer, _ in packets[3:7]]
    packets[5] = (109 - 32, 10.06)
    assert _read_together(make(), packets) == [None, None, None, None, None, "timer", None]


def test_a_timer_refusal_is_bounded_by_the_slack() -> None:
    # the offset of a packet may be below the reference by the slack, not more
    f = make()
    f.check(HEADER, 0, 100, BASE, 10.0)
    t = 10.0 + 0.02 - TIMER_SLACK_S  # 18 ticks = 20.0 ms of device time at once
    assert f.check(HEADER, 0, 118, BASE, t + 1e-6) is None
    assert f.check(HEADER, 0, 137, BASE, t + 1e-6) == "timer"  # 19 more: 21.1 ms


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
    f.reset()  # a timer far ahead of the stream before starts the new one's reference
    assert f.check(HEADER, 0, 9000, BASE, 10.0 + 2 * WIRE_S) is None
    assert f.check(HEADER, 0, 9001, BASE, 10.0 + 3 * WIRE_S) is None


def test_stream_settings_validate_and_name_their_command() -> None:
    assert StreamSettings().command == 0x23 and StreamSettings(timer=False).command == 0x03
    assert StreamSettings().fixed_rate and not StreamSettings(min_change_counts=5).fixed_rate
    with pytest.raises(ValueError, match="min_change_counts must be 0…65535"):
        StreamSettings(min_change_counts=70000)
    with pytest.raises(ValueError, match="delay_ms"):
        StreamSettings(delay_ms=-1)
    with pytest.raises(ValueError, match="max_joint_speed_dps"):
        PlausibilityFilter(CPR, supported_buttons=3, baudrate=115200, max_joint_speed_dps=0)
