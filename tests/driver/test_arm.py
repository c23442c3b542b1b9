"""The driver against the emulator: on the in-memory line where the test is about the session,
on a real pseudo-terminal (and TCP, and pyserial URLs) where it is about the line; no mocks."""

from __future__ import annotations

import gc
import itertools
import os
import time
import warnings
from collections.abc import Callable

import pytest
from driver_helpers import ControlledSource

from idcmm.driver import protocol as P
from idcmm.driver.arm import Arm, ButtonEvent, JointReading
from idcmm.driver.emulator import DEFAULT_IDENTITY, Emulator, PacketRecord, StaticSource
from idcmm.driver.errors import ArmConnectionError, ArmError, SignOnError
from idcmm.driver.params import DAN_3DX_BLOCK, DH05Block
from idcmm.driver.protocol import ProductId, SignOnEcho, StandardPacket
from idcmm.driver.transport import SerialTransport


@pytest.fixture
def arm(emulator: Emulator, open_arm: Callable[..., Arm]) -> Arm:
    return open_arm(transport=emulator.serve_memory())


@pytest.fixture
def pty_arm(emulator: Emulator, open_arm: Callable[..., Arm]) -> Arm:
    """An arm on a real pseudo-terminal, for what is about the line (its baud rate)."""
    return open_arm(emulator.serve_pty())


def expected_deg(joint_deg: tuple[float, ...], cpr=(16384, 16384, 8192, 4096, 4096)) -> list[float]:
    """The sheet's rule by hand: count = round(θ/360·cpr) mod 2^14, θ' = (count & max)·360/cpr."""
    out = []
    for th, c in zip(joint_deg, cpr, strict=True):
        count = round(th / 360 * c) % 16384
        out.append((count & (c - 1)) * 360 / c)
    return out


# ------------------------------------------------------------ session and info
def test_signon_and_info(arm: Arm) -> None:
    info = arm.info
    assert info is not None
    assert info.product_id == "MSCR"
    assert (info.product_name, info.model_name, info.serial) == ("MicroScribe3D", "DX", "40937")
    assert (info.comment, info.param_format, info.version) == (
        "Standard+Beta",
        "Format DH0.5",
        "HCI 2.0",
    )
    assert info.counts_per_rev == (16384, 16384, 8192, 4096, 4096, 0)
    assert info.supported_buttons == 0x03
    assert info.dh05 == DAN_3DX_BLOCK


def test_info_without_beta_and_other_blocks(source: ControlledSource) -> None:
    block = DH05Block((0, 1, 2, 3, 4, 5), (0, 10, 20, 30, 40, 50), (7, 8, 9, 10, 11, -12), 99)
    emu = Emulator(
        source,
        identity={"comment": "Standard", "serial": "123"},
        dh05=block,
        counts_per_rev=(4096, 4096, 2048, 1024, 1024),
    )
    try:
        with Arm(transport=emu.serve_memory(), timeout=0.5) as arm:
            assert arm.info is not None
            assert arm.info.serial == "123"
            assert arm.info.dh05 == DH05Block(block.alpha_raw, block.a_mils, block.d_mils, 0)
            assert arm.info.counts_per_rev[:5] == (4096, 4096, 2048, 1024, 1024)
            source.joint_deg = (10.0, 20.0, 30.0, 40.0, 50.0)
            r = arm.read()
            assert list(r.joint_deg) == pytest.approx(
                expected_deg(source.joint_deg, (4096, 4096, 2048, 1024, 1024))
            )
    finally:
        emu.stop()


def test_wrong_product_id_is_a_signon_error(source: ControlledSource) -> None:
    emu = Emulator(source, identity={"product_id": "IBOX"})
    try:
        arm = Arm(transport=emu.serve_memory(), timeout=0.5)
        with pytest.raises(SignOnError, match=r"expected product id 'MSCR', got 'IBOX'"):
            arm.open()
        arm.close()
    finally:
        emu.stop()


def test_silent_line_is_a_signon_error_naming_what_was_expected() -> None:
    master, slave = os.openpty()
    try:
        arm = Arm(os.ttyname(slave), timeout=0.2, signon_timeout=0.3)
        t0 = time.monotonic()
        with pytest.raises(
            SignOnError, match=r"no IMMC echo .* expected 49 4d 4d 43, received nothing"
        ):
            arm.open()
        assert time.monotonic() - t0 < 1.5
        assert arm._transport is None  # the port was closed again
    finally:
        os.close(master)
        os.close(slave)


def test_missing_port_is_a_connection_error(tmp_path) -> None:
    with pytest.raises(ArmConnectionError, match="cannot open") as err:
        Arm(str(tmp_path / "no-such-tty")).open()
    assert err.value.__cause__ is not None


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="baudrate must be one of"):
        Arm("/dev/null", baudrate=4800)


def test_every_autobaud_rate_is_accepted_and_the_emulator_follows(source: ControlledSource) -> None:
    emu = Emulator(source)
    try:
        path = emu.serve_pty()
        with Arm(path, baudrate=9600, timeout=0.5) as arm:
            arm.read()
            assert emu.baudrate == 9600  # locked onto the host's rate (pty termios)
            t0 = time.monotonic()
            for _ in range(5):
                arm.read()
            # 0x23 is 16 bytes: 16.7 ms at 9600 baud, and the emulator paces honestly
            assert (time.monotonic() - t0) / 5 > 0.016
    finally:
        emu.stop()
    for baud in (14400, 19200, 28800, 38400, 57600, 115200):
        Arm("/dev/null", baudrate=baud)  # accepted


def test_set_baud(pty_arm: Arm, emulator: Emulator) -> None:
    pty_arm.change_baud(38400)
    assert emulator.baudrate == 38400
    assert pty_arm.read().seq == 1


def test_tcp_port(source: ControlledSource, journal: list[PacketRecord]) -> None:
    emu = Emulator(source, journal=journal.append)
    try:
        host, port = emu.serve_tcp()
        assert host == "127.0.0.1"
        with Arm(f"socket://{host}:{port}", timeout=0.5) as arm:
            assert arm.info is not None and arm.info.serial == "40937"
            r = arm.read()
            assert r.counts == journal[-1].counts
    finally:
        emu.stop()


# ------------------------------------------------------------------- samples
def test_single_sample_matches_what_the_emulator_sent(
    arm: Arm, source: ControlledSource, journal: list[PacketRecord]
) -> None:
    source.joint_deg = (305.48583984375, 137.0654296875, -58.18359375, 360.17578125, -79.365234375)
    source.buttons = 2
    t_before = time.monotonic()
    r = arm.read()
    assert isinstance(r, JointReading)
    rec = journal[-1]
    assert r.counts == rec.counts
    # winding: -58.18 deg and 360.18 deg come back in [0, 360)
    assert list(r.joint_deg) == pytest.approx(
        [305.48583984375, 137.0654296875, 301.81640625, 0.17578125, 280.634765625]
    )
    assert list(r.joint_deg) == pytest.approx(expected_deg(source.joint_deg))
    assert r.counts[5] == 8416 and len(r.counts) == 6
    assert r.buttons == 2
    assert r.t_device is not None and 0 <= r.t_device < 16384
    assert rec.t_written <= r.t and r.t - t_before < 0.5
    assert arm.read().seq == r.seq + 1


def test_home_and_marker(arm: Arm) -> None:
    arm.home()
    arm.insert_marker(0x55)
    assert arm.read().seq == 1


# ----------------------------------------------------------------- streaming
def test_fixed_rate_stream_matches_journal_and_line_rate(
    arm: Arm, journal: list[PacketRecord], source: ControlledSource
) -> None:
    journal.clear()
    arm.start_stream()
    readings = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.5:
        ev = arm.next_event(0.5)
        assert isinstance(ev, JointReading)
        readings.append(ev)
    arm.stop_stream()
    # 16-byte packets at 115200 baud: 720 per second at most
    rate = len(readings) / 0.5
    assert 400 < rate <= 740  # the bench measures it precisely; this is a loaded CI box
    assert [r.seq for r in readings] == list(
        range(readings[0].seq, readings[0].seq + len(readings))
    )
    sent = [rec.counts for rec in journal[: len(readings)]]
    assert [r.counts for r in readings] == sent
    assert all(r.t >= rec.t_written for r, rec in zip(readings, journal, strict=False))
    assert arm.stats.decode_errors == 0


def test_stream_with_delay_and_no_timer(arm: Arm) -> None:
    arm.start_stream(delay_ms=20, timer=False)
    got = [arm.next_event(1.0) for _ in range(6)]
    arm.stop_stream()
    assert all(isinstance(r, JointReading) and r.t_device is None for r in got)
    gaps = [b.t - a.t for a, b in itertools.pairwise(got)]
    assert sum(gaps) / len(gaps) == pytest.approx(0.020, abs=0.006)


def test_change_triggered_stream(arm: Arm, source: ControlledSource) -> None:
    arm.start_stream(min_change_counts=10, button_mask=0x01)
    assert arm.next_event(0.15) is None  # still: nothing to report
    source.joint_deg = (10.0 + 360 * 20 / 16384, *source.joint_deg[1:])  # 20 counts on joint 1
    r = arm.next_event(0.5)
    assert isinstance(r, JointReading)
    assert arm.next_event(0.1) is None
    source.joint_deg = (source.joint_deg[0] + 360 * 5 / 16384, *source.joint_deg[1:])  # 5 < 10
    assert arm.next_event(0.15) is None
    source.buttons = 1  # a masked click triggers a packet and comes first as an event
    ev = arm.next_event(0.5)
    assert ev == ButtonEvent(ev.seq, ev.t, 0, True, 1)
    r2 = arm.next_event(0.1)
    assert isinstance(r2, JointReading) and r2.seq == ev.seq and r2.buttons == 1
    arm.stop_stream()


def test_pedal_events_come_before_their_reading(arm: Arm, source: ControlledSource) -> None:
    arm.start_stream()
    assert isinstance(arm.next_event(0.5), JointReading)
    source.buttons = 3
    events = []
    while len([e for e in events if isinstance(e, ButtonEvent)]) < 2:
        events.append(arm.next_event(0.5))
    presses = [e for e in events if isinstance(e, ButtonEvent)]
    assert [(e.button, e.pressed, e.buttons) for e in presses] == [(0, True, 3), (1, True, 3)]
    nxt = arm.next_event(0.5)
    assert isinstance(nxt, JointReading) and nxt.buttons == 3 and nxt.seq == presses[0].seq
    source.buttons = 1
    while not isinstance(ev := arm.next_event(0.5), ButtonEvent):
        pass
    assert (ev.button, ev.pressed, ev.buttons) == (1, False, 1)
    arm.stop_stream()


def test_cancel_and_restart(arm: Arm, journal: list[PacketRecord]) -> None:
    arm.start_stream()
    first = arm.next_event(0.5)
    arm.stop_stream()
    assert not arm.streaming
    sent = len(journal)
    time.sleep(0.05)
    assert len(journal) == sent  # the device really stopped
    r = arm.read()
    assert r.counts == journal[-1].counts
    arm.start_stream(delay_ms=5)
    again = arm.next_event(0.5)
    assert isinstance(first, JointReading) and isinstance(again, JointReading)
    assert again.seq > r.seq
    with pytest.raises(ArmError, match="stop_stream"):
        arm.read()
    arm.stop_stream()


def test_next_event_without_stream_is_an_error(arm: Arm) -> None:
    with pytest.raises(ArmError, match="start_stream"):
        arm.next_event(0.1)


# ------------------------------------------------------------------ lifetime
def test_close_is_idempotent_and_ends_the_session(emulator: Emulator) -> None:
    arm = Arm(transport=emulator.serve_memory(), timeout=0.5)
    with arm:
        arm.start_stream()
        arm.next_event(0.5)
    arm.close()
    arm.close()
    time.sleep(0.05)
    assert emulator._conn.state.value == "signon"  # END_SESSION arrived


def test_unclosed_arm_warns(emulator: Emulator) -> None:
    arm = Arm(transport=emulator.serve_memory(), timeout=0.5)
    arm.open()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        del arm
        gc.collect()
    assert any(issubclass(w.category, ResourceWarning) for w in caught)


def test_default_identity_is_dans_3dx() -> None:
    assert DEFAULT_IDENTITY["serial"] == "40937"
    assert StaticSource().sample(0.0)[0][0] == pytest.approx(305.48583984375)


def test_zero_timeout_takes_what_has_arrived(arm: Arm) -> None:
    arm.start_stream()
    time.sleep(0.05)
    assert isinstance(arm.next_event(0), JointReading)
    arm.stop_stream()


def test_emulator_url() -> None:
    with Arm("emulator://?seed=3&preset=static", timeout=0.5) as arm:
        assert arm.info is not None and arm.info.serial == "40937"
        assert arm.read().counts == (13903, 6238, 6868, 2, 3193, 8416)
    with pytest.raises(
        ArmConnectionError, match=r"unknown option 'bogus'.*emulator://\[\?seed=N\]"
    ):
        Arm("emulator://?bogus=1").open()


def test_emulator_answers_every_standard_command_byte(emulator: Emulator) -> None:
    port = emulator.serve_memory()
    port.open()
    host = P.Connection(P.HOST)

    def events_until(n: int) -> list[object]:
        out: list[object] = []
        deadline = time.monotonic() + 2.0
        while len(out) < n and time.monotonic() < deadline:
            host.receive_data(port.read(0.05))
            while (ev := host.next_event()) is not P.NEED_DATA:
                out.append(ev)
        return out

    try:
        for _ in range(5):  # the emulator locks after three attempts
            port.write(host.send(P.SignOnAttempt()))
            time.sleep(0.015)
            host.receive_data(port.read(0))
            if isinstance(host.next_event(), SignOnEcho):
                break
        port.write(host.send(P.Begin()))
        assert events_until(1) == [ProductId("MSCR")]
        for cmd in range(0x40):
            unknown = P.UnknownCommand(0xD5 if cmd == 0x10 else 0xD4)
            port.write(host.send(unknown) + host.send(P.StandardRequest(cmd | 0x80)))
            (ev,) = events_until(1)
            assert isinstance(ev, StandardPacket) and ev.command == cmd | 0x80
            _, timer, n_an, _, n_enc = P.LAYOUTS[cmd]
            assert len(ev.encoders) == n_enc and len(ev.analogs) == n_an
            assert (ev.timer is not None) == timer
            if n_enc >= 6:
                assert ev.encoders[5] == 8416
            if n_enc == 7:
                assert ev.encoders[6] == 0
        assert host.decode_errors == 0
    finally:
        port.close()


def test_transport_on_a_port_without_descriptor() -> None:
    t = SerialTransport("loop://", baudrate=115200)
    t.open()
    try:
        t.write(b"\x83abc")
        assert t.read(0.5) == b"\x83abc"
        assert t.read(0) == b""
        t0 = time.monotonic()
        assert t.read(0.1) == b""
        assert 0.09 <= time.monotonic() - t0 < 0.5
    finally:
        t.close()
        t.close()
