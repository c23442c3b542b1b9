"""The emulator's device model alone: requests in, outputs out, no thread, no line, no clock."""

from __future__ import annotations

from driver_helpers import ControlledSource

from idcmm.driver import protocol as P
from idcmm.driver.emulator._device import BaudChange, Device, Packet


def requests(device: Device, data: bytes) -> list[P.Event]:
    device.conn.receive_data(data)
    out = []
    while (ev := device.conn.next_event()) is not P.NEED_DATA:
        out.append(ev)
    return out


def signed_on(source: ControlledSource) -> Device:
    device = Device(source, autobaud_attempts=1)
    (attempt,) = requests(device, P.SIGNON_ATTEMPT)
    assert device.answer(attempt, 0.0, 115200) == [BaudChange(115200), P.SIGNON]
    (begin,) = requests(device, P.BEGIN)
    assert device.answer(begin, 0.0, 115200) == [b"MSCR\0"]
    return device


def test_locks_on_after_three_attempts_and_never_below_9600() -> None:
    device = Device(ControlledSource())
    attempt = P.SignOnAttempt()
    assert device.answer(attempt, 0.0, 4800) == []  # not counted either
    assert device.answer(attempt, 0.0, 9600) == []
    assert device.answer(attempt, 0.0, 9600) == []
    assert device.answer(attempt, 0.0, 9600) == [BaudChange(9600), P.SIGNON]
    assert device.conn.state is P.State.LOCKED


def test_set_baud_echoes_at_the_old_rate_then_switches() -> None:
    device = signed_on(ControlledSource())
    (ev,) = requests(device, P.set_baud_request(38400))
    assert device.answer(ev, 1.0, 115200) == [b"\xc4", BaudChange(38400)]


def test_a_sample_carries_counts_timer_and_the_roll_constant() -> None:
    source = ControlledSource((90.0, 180.0, 45.0, 0.0, 270.0))
    device = signed_on(source)
    (ev,) = requests(device, b"\x23")
    (pkt,) = device.answer(ev, 0.5, 115200)  # 0.5 s after power-up: 450 ticks
    assert isinstance(pkt, Packet)
    # θ/360 · cpr: 4096, 8192, 1024, 0, 3072 (16384, 16384, 8192, 4096, 4096 counts a turn)
    assert pkt.counts == (4096, 8192, 1024, 0, 3072, 8416)
    assert pkt.data == P.build_packet(0x23, 0, pkt.counts, timer=450)


def test_change_triggered_stream_fires_on_threshold_or_masked_button() -> None:
    source = ControlledSource()
    device = signed_on(source)
    request = P.report_motion_request(command=0x03, button_mask=0x01, encoder_thresholds=(10,) * 6)
    (rm,) = requests(device, request)
    assert device.answer(rm, 0.0, 115200) == [b"\xcf"]
    assert device.changed_packet(0.01) is None
    source.joint_deg = (source.joint_deg[0] + 360 * 9 / 16384, *source.joint_deg[1:])
    assert device.changed_packet(0.02) is None  # 9 counts < 10
    source.joint_deg = (source.joint_deg[0] + 360 * 1 / 16384, *source.joint_deg[1:])
    assert device.changed_packet(0.03) is not None  # 10 counts
    source.buttons = 1
    pkt = device.changed_packet(0.04)
    assert pkt is not None and pkt.buttons == 1
    (stop,) = requests(device, b"\x00")
    device.answer(stop, 0.05, 115200)
    assert device.stream is None  # any command ends a stream
