"""The driver's plausibility checks on hand-built byte streams (the in-memory line, the codec).

The emulator signs the arm on and starts a change-triggered stream that never
fires (the joints stand still); every streamed packet then comes from the
test, written onto the line with ``faults.write``. The limits are worked out
by hand from the physics: 720°/s for one packet time (16 bytes × 10 bits at
115 200 baud = 1.3889 ms) is 1.0°, i.e. 2 × 16384 × 0.0013889 = 45.5 counts on
a 16384-count joint, 11.4 on a 4096-count one, plus one count of rounding.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence

import pytest

from idcmm.driver import protocol as P
from idcmm.driver.arm import Arm, ButtonEvent, JointReading
from idcmm.driver.emulator import Emulator

BASE = (1000, 2000, 3000, 500, 700)


@pytest.fixture
def quiet(emulator: Emulator) -> Iterator[tuple[Arm, Emulator]]:
    arm = Arm(transport=emulator.serve_memory(), timeout=0.5)
    arm.open()
    arm.start_stream(min_change_counts=10000)  # the source stands still: the emulator is silent
    assert arm.next_event(0.05) is None
    yield arm, emulator
    arm.close()


def pkt(counts: Sequence[int], timer: int, buttons: int = 0) -> bytes:
    return P.build_packet(0x23, buttons, [*counts, 8416], timer=timer)


def moving(n: int, step: Sequence[int], timer0: int = 100) -> list[bytes]:
    """``n`` packets, joint i moving ``step[i]`` counts a packet, timer 1 tick a packet."""
    return [pkt([b + k * s for b, s in zip(BASE, step, strict=True)], timer0 + k) for k in range(n)]


def readings(arm: Arm, wait: float = 0.3) -> list[JointReading]:
    """Every reading until the line has been quiet for ``wait`` s (button events dropped)."""
    out = []
    while (ev := arm.next_event(wait)) is not None:
        if isinstance(ev, JointReading):
            out.append(ev)
    return out


def test_smooth_fast_motion_is_all_accepted(quiet: tuple[Arm, Emulator]) -> None:
    arm, emu = quiet
    # 46 counts a packet on the 16384-count joints (≤ 45.5 + 1), 23 on the 8192-count one
    # (≤ 22.8 + 1), 12 on the 4096-count ones (≤ 11.4 + 1): just under 720°/s everywhere
    sent = moving(60, (46, -46, 23, 12, -12))
    emu.faults.write(b"".join(sent))
    got = readings(arm)
    assert [r.counts for r in got] == [_counts(p) for p in sent]
    assert arm.stats.implausible == 0 and arm.stats.implausible_by == {}


def _counts(packet: bytes) -> tuple[int, ...]:
    return tuple((packet[4 + 2 * i] << 7) | packet[5 + 2 * i] for i in range(6))


def test_one_count_over_the_speed_limit_is_a_spike(quiet: tuple[Arm, Emulator]) -> None:
    arm, emu = quiet
    sent = moving(3, (0, 0, 0, 0, 0))
    sent.append(pkt((BASE[0] + 47, *BASE[1:]), 103))  # 47 > 46.5 counts in one packet time
    emu.faults.write(b"".join(sent))
    got = readings(arm)
    assert [r.counts for r in got] == [_counts(p) for p in sent[:3]]
    assert arm.stats.implausible_by == {"spike": 1}


@pytest.mark.parametrize(
    ("byte", "bit", "jump"),
    [(4, 0, 128), (6, 3, 1024), (5, 6, 64), (12, 0, 128), (13, 4, 16)],
    ids=["j0-hi-bit0", "j1-hi-bit3", "j0-lo-bit6", "j4-hi-bit0", "j4-lo-bit4"],
)
def test_flipped_encoder_bit_costs_the_packet_and_its_successor(
    quiet: tuple[Arm, Emulator], byte: int, bit: int, jump: int
) -> None:
    arm, emu = quiet
    sent = moving(8, (3, 3, 2, 1, 1))
    damaged = bytearray(sent[4])
    delta = -jump if damaged[byte] >> bit & 1 else jump  # a set bit cleared, or a clear one set
    damaged[byte] ^= 1 << bit
    emu.faults.write(b"".join([*sent[:4], bytes(damaged), *sent[5:]]))
    got = readings(arm)
    # the successor is refused too: it is compared with the packet received before it
    assert [r.counts for r in got] == [_counts(p) for p in (*sent[:4], *sent[6:])]
    assert arm.stats.implausible_by == {"spike": 2}
    # without the checks the damage is a well-formed packet, published as it came
    arm.plausibility = False
    emu.faults.write(b"".join([*sent[:4], bytes(damaged), *sent[5:]]))
    raw = readings(arm)
    joint = (byte - 4) // 2
    assert len(raw) == 8 and raw[4].counts[joint] - _counts(sent[4])[joint] == delta


def test_dropped_bytes_and_the_next_header_fail_framing(quiet: tuple[Arm, Emulator]) -> None:
    arm, emu = quiet
    sent = moving(6, (2, 2, 1, 1, 1))
    short = sent[2][:6] + sent[2][8:]  # joint 1's two bytes dropped
    headless = sent[3][1:]  # and the next packet's header
    line = [*sent[:2], short, headless, *sent[4:]]
    emu.faults.write(b"".join(line))
    got = readings(arm)
    # the short packet was padded with two bytes of the next one's payload: refused; the
    # rest of that payload is garbage; the packet after it is compared with sent[1] (3 ticks)
    assert [r.counts for r in got] == [_counts(p) for p in (*sent[:2], *sent[4:])]
    assert arm.stats.implausible_by == {"framing": 1}
    arm.plausibility = False
    emu.faults.write(b"".join(line))
    raw = readings(arm)
    assert len(raw) == 5 and raw[2].counts != _counts(sent[2])  # the padded packet, wrong


def test_dropped_bytes_split_across_reads_fail_framing(quiet: tuple[Arm, Emulator]) -> None:
    arm, emu = quiet
    sent = moving(4, (2, 2, 1, 1, 1))
    emu.faults.write(b"".join(sent[:1]) + sent[1][:6] + sent[1][8:])  # ends 2 bytes short
    first = readings(arm, 0.05)
    assert [r.counts for r in first] == [_counts(sent[0])]
    emu.faults.write(sent[2][1:] + sent[3])  # headerless: the padding comes in a later read
    got = readings(arm)
    assert [r.counts for r in got] == [_counts(sent[3])]
    assert arm.stats.implausible_by == {"framing": 1}


def test_timer_running_ahead_of_the_host_clock(quiet: tuple[Arm, Emulator]) -> None:
    arm, emu = quiet
    sent = moving(6, (1, 0, 0, 0, 0))
    jumped = pkt(_counts(sent[3])[:5], 103 + 256)  # bit 1 of the timer's high byte set
    emu.faults.write(b"".join([*sent[:3], jumped, *sent[4:]]))
    got = readings(arm)
    # 256 ticks = 284 ms ahead of the packets before it, which arrived within milliseconds:
    # refused. It does not become the timer's reference, so the genuine 104 after it is
    # kept (the rule before compared 104 with the jumped packet and refused it too).
    assert [r.t_device for r in got] == [100, 101, 102, 104, 105]
    assert arm.stats.implausible_by == {"timer": 1}


def test_timer_may_advance_as_far_as_host_time_did(quiet: tuple[Arm, Emulator]) -> None:
    arm, emu = quiet
    emu.faults.write(pkt(BASE, 100))
    first = readings(arm, 0.05)  # read, then 50 ms of quiet, before the next one comes
    time.sleep(0.3)
    emu.faults.write(pkt(BASE, 100 + 250))  # 278 ms later by the device, ≥ 350 ms by the host
    # 1.39 s after the first by the device, ~0.35 s by the host: a host stalled for over a
    # second between the two writes would let it pass, so the margin is wide on a busy machine
    emu.faults.write(pkt(BASE, 100 + 1250))
    got = first + readings(arm)
    assert [r.t_device for r in got] == [100, 350]
    assert arm.stats.implausible_by == {"timer": 1}


def test_a_flip_hidden_by_a_late_read_is_refused_by_the_packet_after_it(
    quiet: tuple[Arm, Emulator],
) -> None:
    arm, emu = quiet
    emu.faults.write(b"".join(pkt(BASE, timer) for timer in (100, 101, 102)))  # on time
    first = readings(arm, 0.05)
    time.sleep(0.1)
    # then eight packets that say they were sent a tick apart right after those, read in one
    # go 0.1 s and more later (a starved reader): 105's timer flipped 32 ticks ahead (137).
    # Its offset is still 0.1 - 35/900 = 61 ms above the earliest arrival the packets
    # before allow, so the floor passes it; 106 after it in the same read gives it away.
    burst = [103, 104, 105 + 32, 106, 107, 108, 109, 110]
    emu.faults.write(b"".join(pkt(BASE, timer) for timer in burst))
    got = first + readings(arm)
    assert [r.t_device for r in got] == [100, 101, 102, 103, 104, 106, 107, 108, 109, 110]
    assert arm.stats.implausible_by == {"timer": 1}


def test_button_the_arm_lacks_is_refused(quiet: tuple[Arm, Emulator]) -> None:
    arm, emu = quiet
    assert arm.info is not None and arm.info.supported_buttons == 0x03
    sent = [pkt(BASE, 100), pkt(BASE, 101, 0x10), pkt(BASE, 102, 0x02), pkt(BASE, 103, 0x02)]
    emu.faults.write(b"".join(sent))
    events = []
    while (ev := arm.next_event(0.3)) is not None:
        events.append(ev)
    assert [type(e) for e in events] == [JointReading, ButtonEvent, JointReading, JointReading]
    assert [e.t_device for e in events if isinstance(e, JointReading)] == [100, 102, 103]
    assert arm.stats.implausible_by == {"buttons": 1}


def test_quiet_stream_still_delivers_its_last_packet(quiet: tuple[Arm, Emulator]) -> None:
    arm, emu = quiet
    emu.faults.write(pkt(BASE, 100))  # one packet, nothing after it
    t0 = time.monotonic()
    r = arm.next_event(0.5)
    assert isinstance(r, JointReading) and r.t_device == 100
    assert time.monotonic() - t0 < 0.1
    # split across two reads, nothing after: delivered after the bounded framing wait
    whole = pkt((BASE[0] + 1, *BASE[1:]), 101)
    emu.faults.write(whole[:5])
    assert arm.next_event(0.05) is None  # the first read: an incomplete packet
    emu.faults.write(whole[5:])
    t0 = time.monotonic()
    r = arm.next_event(0.5)
    assert isinstance(r, JointReading) and r.t_device == 101
    assert time.monotonic() - t0 < 0.1
    assert arm.stats.implausible == 0


def test_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="max_joint_speed_dps"):
        Arm("/dev/null", max_joint_speed_dps=0.0)
