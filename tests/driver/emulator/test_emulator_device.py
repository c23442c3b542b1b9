"""The emulator's device model alone: requests in, outputs out, no thread, no line, no clock."""

from __future__ import annotations

import pytest
from driver_helpers import ControlledSource

from idcmm.driver import protocol as P
from idcmm.driver.emulator._device import BaudChange, Device, Packet


def requests(device: Device, data: bytes) -> list[P.Event]:
    device.conn.receive_data(data)
    out = []
    while (ev := device.conn.next_event()) is not P.NEED_DATA:
        out.append(ev)
    return out


def signed_on(source: ControlledSource, device: Device | None = None) -> Device:
    """A device in session at 115 200 baud (one attempt to lock, unless ``device`` says)."""
    device = device or Device(source, autobaud_attempts=1)
    (attempt,) = requests(device, P.SIGNON_ATTEMPT)
    assert device.answer(attempt, 0.0, 115200) == [BaudChange(115200), P.SIGNON]
    (begin,) = requests(device, P.BEGIN)
    assert device.answer(begin, 0.0, 115200) == [b"MSCR\0"]
    return device


def _paced(device: Device, outputs: list[object]) -> list[object]:
    """What the emulator does with the outputs' rate changes (it paces the line)."""
    for out in outputs:
        if isinstance(out, BaudChange):
            device.baudrate = out.baud
    return outputs


def test_locks_on_after_three_attempts_and_never_below_9600() -> None:
    device = Device(ControlledSource())
    attempt = P.SignOnAttempt()
    assert device.answer(attempt, 0.0, 4800) == []  # not counted either
    assert device.answer(attempt, 0.0, 9600) == []
    assert device.answer(attempt, 0.0, 9600) == []
    assert device.answer(attempt, 0.0, 9600) == [BaudChange(9600), P.SIGNON]
    assert device.conn.state is P.State.LOCKED


def test_set_baud_echoes_at_the_old_rate_then_switches() -> None:
    """The echo alone: the manual's word (HCI.md §1); the SDK's table, which counts a byte
    after it, is never exercised on the wire, and no capture has a SET_BAUD."""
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


def test_locks_on_only_at_a_rate_its_autobaud_knows() -> None:
    """HCI.md: 9600 … 115 200. At 230 400 and up the arm hears noise and never locks."""
    device = Device(ControlledSource())
    attempt = P.SignOnAttempt()
    for baud in (230400, 460800, 921600, 4800):
        assert not device.hears(baud)
        assert [device.answer(attempt, 0.0, baud) for _ in range(6)] == [[]] * 6
    assert device.hears(14400) and device.hears(None)  # a TCP line has no rate
    assert [device.answer(attempt, 0.0, 115200) for _ in range(3)] == [
        [],
        [],
        [BaudChange(115200), P.SIGNON],
    ]


def test_locked_it_hears_its_own_rate_only_until_end_session() -> None:
    device = Device(ControlledSource())
    attempt = P.SignOnAttempt()
    for _ in range(3):
        _paced(device, device.answer(attempt, 0.0, 9600))
    assert device.locked and device.baudrate == 9600
    assert device.hears(9600) and not device.hears(115200) and not device.hears(19200)
    (begin,) = requests(device, P.BEGIN)
    assert device.answer(begin, 0.0, 9600) == [b"MSCR\0"]
    (end,) = requests(device, bytes([P.END_SESSION]))
    assert device.answer(end, 0.0, 9600) == [b"\xc5"]  # echoed, at the old rate
    assert device.conn.state is P.State.SIGNON and not device.locked
    # back to the power-up baud detection: three attempts again, at any rate it knows
    assert device.hears(115200)
    assert [device.answer(attempt, 0.0, 115200) for _ in range(3)] == [
        [],
        [],
        [BaudChange(115200), P.SIGNON],
    ]


def test_an_attempt_after_the_lock_is_echoed_at_once() -> None:
    """The SDK's next C5 IMMC, sent before it saw the echo, ends no session: still locked."""
    device = Device(ControlledSource())
    attempt = P.SignOnAttempt()
    for _ in range(3):
        _paced(device, device.answer(attempt, 0.0, 19200))
    assert device.conn.state is P.State.LOCKED
    events = requests(device, P.SIGNON_ATTEMPT)
    assert events == [P.EndSession(), P.SignOnAttempt()]
    assert device.answer(events[0], 0.0, 19200) == []  # no echo: there was no session
    assert device.answer(events[1], 0.0, 19200) == [BaudChange(19200), P.SIGNON]


def test_power_cycle_forgets_the_lock() -> None:
    device = signed_on(ControlledSource())
    device.power_cycle(1.0)
    assert not device.locked and device.baudrate == 115200
    assert device.conn.state is P.State.SIGNON


def _home_pos(device: Device, now: float) -> list[object]:
    (ev,) = requests(device, bytes([P.HOME_POS]))
    return device.answer(ev, now, 115200)


def test_home_pos_reloads_the_home_counts_where_the_arm_stands() -> None:
    source = ControlledSource((90.0, 180.0, 45.0, 0.0, 270.0))
    device = signed_on(source)
    (ev,) = requests(device, b"\x03")
    (first,) = device.answer(ev, 0.1, 115200)
    assert isinstance(first, Packet)
    assert first.counts[:5] == (4096, 8192, 1024, 0, 3072)  # θ/360·cpr: the power-on preload
    # the arm moves 100 counts on joint 1 (100 × 360/16384 °) and is homed there: its
    # registers read the home counts again (here, as no home counts are stored, those of
    # its first sample after power-up, the preload of an arm switched on in its rest)
    source.joint_deg = (90.0 + 100 * 360 / 16384, *source.joint_deg[1:])
    assert _home_pos(device, 0.2) == [b"\xc2"]  # echo only, as before
    (ev,) = requests(device, b"\x03")
    (pkt,) = device.answer(ev, 0.3, 115200)
    assert isinstance(pkt, Packet) and pkt.counts[:5] == (4096, 8192, 1024, 0, 3072)
    # and counts from there: 5 counts more on joint 1 read as 4101
    source.joint_deg = (90.0 + 105 * 360 / 16384, *source.joint_deg[1:])
    (ev,) = requests(device, b"\x03")
    (pkt,) = device.answer(ev, 0.4, 115200)
    assert isinstance(pkt, Packet) and pkt.counts[:5] == (4101, 8192, 1024, 0, 3072)
    # a power cycle in the new place: the registers start as the source says again
    device.power_cycle(0.5)
    device = signed_on(source, device)
    (ev,) = requests(device, b"\x03")
    (pkt,) = device.answer(ev, 0.6, 115200)
    assert isinstance(pkt, Packet) and pkt.counts[:5] == (4201, 8192, 1024, 0, 3072)


def test_home_pos_loads_the_stored_home_counts() -> None:
    home = (13903, 6238, 6868, 4098, 3193)  # DAN's 3DX in its rest (HCI.md §6)
    source = ControlledSource((10.0, 20.0, 30.0, 40.0, 50.0))
    device = signed_on(source, Device(source, autobaud_attempts=1, home_counts=home))
    assert _home_pos(device, 0.1) == [b"\xc2"]
    (ev,) = requests(device, b"\x03")
    (pkt,) = device.answer(ev, 0.2, 115200)
    assert isinstance(pkt, Packet) and pkt.counts == (*home, 8416)
    with pytest.raises(ValueError, match="home_counts must be 5 values"):
        Device(source, home_counts=(1, 2, 3))


def test_identity_strings_fit_the_sdk_s_32_byte_buffers() -> None:
    source = ControlledSource()
    assert Device(source, identity={"serial": "9" * 31}).identity["serial"] == "9" * 31
    for bad in ("9" * 32, "", "40\x0037", "серийный"):
        with pytest.raises(ValueError, match="identity serial must be"):
            Device(source, identity={"serial": bad})


class _Moving:
    """A source that is a function of time: joint 1 turns 100 counts (16384/rev) a second."""

    def sample(self, t: float) -> tuple[tuple[float, ...], int]:
        return (90.0 + t * 100 * 360 / 16384, 180.0, 45.0, 0.0, 270.0), 0


def test_home_pos_before_any_packet_reloads_the_power_up_pose() -> None:
    """The arm moved since power-up and nothing was read: HOME_POS still loads the rest."""
    source = _Moving()
    device = Device(source, autobaud_attempts=1, now=10.0)  # powered up at t = 10
    (attempt,) = requests(device, P.SIGNON_ATTEMPT)
    device.answer(attempt, 10.0, 115200)
    (begin,) = requests(device, P.BEGIN)
    device.answer(begin, 10.0, 115200)
    assert _home_pos(device, 12.0) == [b"\xc2"]  # 200 counts on from the rest
    (ev,) = requests(device, b"\x03")
    (pkt,) = device.answer(ev, 12.0, 115200)
    assert isinstance(pkt, Packet) and pkt.counts[:5] == (4096 + 1000, 8192, 1024, 0, 3072)
