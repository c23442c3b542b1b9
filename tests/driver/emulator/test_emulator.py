"""The emulator as strict as the arm, and the one place emulated arms are built (its URL)."""

from __future__ import annotations

import time

import pytest
import serial
from driver_helpers import ControlledSource

from idcmm.driver import protocol as P
from idcmm.driver.arm import Arm, JointReading
from idcmm.driver.emulator import Emulator, StaticSource
from idcmm.driver.errors import ArmTimeoutError, SignOnError
from idcmm.driver.urlhandler.protocol_emulator import (
    EmulatedArm,
    emulator_for_url,
    emulator_url,
    parse_url,
    preset_names,
)


def _signon_answer(port: serial.Serial, seconds: float) -> bytes:
    """What the device says to the SDK's sign-on attempts (C5 IMMC every 15 ms) in ``seconds``."""
    got = b""
    end = time.monotonic() + seconds
    while time.monotonic() < end and P.SIGNON not in got:
        port.write(P.signon_request())
        time.sleep(0.015)
        got += port.read(port.in_waiting)
    return got


@pytest.mark.parametrize("baud", [1200, 2400, 4800])
def test_no_signon_below_9600_baud(baud: int) -> None:
    """HCI.md: the arm's autobaud tries 9600…115200 only; below that it answers nothing."""
    with Emulator(StaticSource(), seed=1) as emu:
        port = serial.Serial(emu.serve_pty(), baud, timeout=0)
        try:
            assert _signon_answer(port, 0.3) == b""
            port.baudrate = 9600  # the same line at a rate the arm knows: it locks on
            assert P.SIGNON in _signon_answer(port, 1.0)
        finally:
            port.close()


def test_a_polling_host_pays_for_its_own_bytes() -> None:
    """One request byte and a 12-byte reply (0x01: five encoders) are 13 byte times a round.

    At 115200 baud that allows 886 replies/s; pacing only the device's bytes gave 961.
    """
    with Arm("emulator://?preset=static", timeout=0.5) as arm:
        port = arm._require()._port  # the arm's own open port, already signed on
        assert port is not None
        n = 300
        reply = P.packet_size(0x01)
        assert reply == 12
        start = time.monotonic()
        for _ in range(n):
            port.write(b"\x01")
            got = b""
            while len(got) < reply:
                got += port.read(reply - len(got)) or b""
        rate = n / (time.monotonic() - start)
    assert rate <= 115200 / 10 / 13 * 1.002  # ≈ 886 replies/s at most


def test_url_options_round_trip() -> None:
    url = emulator_url("static", seed=4, baud=9600, serial="S1")
    opts = parse_url(url)
    assert (opts.preset, opts.seed, opts.baud, opts.serial) == ("static", 4, 9600, "S1")
    assert parse_url("emulator://").preset == "wander"


def test_unknown_preset_names_the_known_ones() -> None:
    assert {"static", "wander"} <= set(preset_names())
    with pytest.raises(ValueError, match=r"unknown emulator preset 'nope'; known: .*static"):
        emulator_for_url("emulator://?preset=nope")


def test_a_joint_source_handed_in_and_the_serial_from_the_url() -> None:
    source = StaticSource(joint_deg=(90.0, 180.0, 45.0, 0.0, 270.0))
    emu = emulator_for_url(
        "emulator://?serial=X42", arm=EmulatedArm(source, counts_per_rev=(4096,) * 5)
    )
    with emu, Arm(transport=emu.serve_memory(), timeout=0.5) as arm:
        assert arm.info is not None and arm.info.serial == "X42"
        assert arm.info.counts_per_rev[:5] == (4096,) * 5
        assert arm.read().counts[:5] == (1024, 2048, 512, 0, 3072)  # θ/360·4096


@pytest.mark.parametrize("baud", [230400, 460800, 921600])
def test_no_signon_above_115200_baud(baud: int) -> None:
    """HCI.md: the arm's autobaud stops at 115 200; a host at a higher rate hears nothing."""
    with Emulator(StaticSource(), seed=1) as emu:
        port = serial.Serial(emu.serve_pty(), baud, timeout=0)
        try:
            assert _signon_answer(port, 0.3) == b""
            assert emu.noise_bytes_in > 0
            port.baudrate = 115200
            assert P.SIGNON in _signon_answer(port, 1.0)
        finally:
            port.close()


def test_another_rate_is_noise_until_end_session_at_the_locked_one() -> None:
    """A session at 9600 stays open across the host's change to 115 200 without SET_BAUD:
    the arm hears garbage, the host too, until END_SESSION at 9600 (or a power cycle)."""
    with Emulator(StaticSource(), seed=1) as emu:
        path = emu.serve_pty()
        arm = Arm(path, baudrate=9600, timeout=0.5, signon_timeout=0.3)
        arm.open()
        try:
            arm.start_stream()
            assert isinstance(arm.next_event(0.5), JointReading)
            port = arm._require()
            port.set_baudrate(115200)  # behind the driver's back: no SET_BAUD
            switched = time.monotonic()
            errors = arm.stats.decode_errors
            got = []
            while (ev := arm.next_event(0.25 - (time.monotonic() - switched))) is not None:
                got.append(ev)
            # the stream still runs, as noise: what was on its way when the rate changed
            # comes in, then nothing but decode errors
            assert [r for r in got if r.t > switched + 0.05] == []
            assert arm.stats.decode_errors > errors
            port.set_baudrate(9600)
            arm.stop_stream()
            port.set_baudrate(115200)
            with pytest.raises(ArmTimeoutError, match="stopped answering"):
                arm.read()  # and the reset probe's attempts at 115 200 are noise too
            assert emu.noise_bytes_in > 0
        finally:
            arm.close()  # its END_SESSION at 115 200 is noise as well: still locked at 9600
        assert emu.device.locked and emu.baudrate == 9600
        with pytest.raises(SignOnError, match="no IMMC echo at 115200 baud"):
            Arm(path, baudrate=115200, signon_timeout=0.3).open()
        with Arm(path, baudrate=9600, timeout=0.3) as arm:  # C5 at 9600 ends the old session
            assert arm.read().counts[5] == 8416
        # its close() ended that one at 9600: the arm detects the baud afresh
        with Arm(path, baudrate=115200, timeout=0.3) as arm:
            assert arm.read().counts[5] == 8416
            assert emu.baudrate == 115200


def test_after_end_session_the_driver_signs_on_through_the_baud_detection() -> None:
    """END_SESSION sends the arm back to its power-up detection: up to six attempts (the
    SDK's notes say 3 to 6), which the driver's sign-on repeats for until the echo."""
    sent: list[bytes] = []
    emu = Emulator(StaticSource(), autobaud_attempts=6, tap=lambda d, b: sent.append(b))
    with emu:
        transport = emu.serve_memory()
        with Arm(transport=transport, timeout=0.3) as arm:
            first = arm.read()
        assert emu.device.conn.state is P.State.SIGNON and not emu.device.locked
        sent.clear()
        with Arm(transport=transport, timeout=0.3) as arm:
            assert arm.read().counts == first.counts
        attempts = b"".join(sent).count(P.SIGNON_ATTEMPT)
        assert attempts >= 6  # each of them to the host and the echo back


def test_home_pos_through_the_driver_makes_the_registers_read_home() -> None:
    source = ControlledSource((90.0, 180.0, 45.0, 0.0, 270.0))
    with Emulator(source) as emu, Arm(transport=emu.serve_memory(), timeout=0.5) as arm:
        assert arm.read().counts[:5] == (4096, 8192, 1024, 0, 3072)  # the power-on preload
        source.joint_deg = (90.0 + 100 * 360 / 16384, *source.joint_deg[1:])
        assert arm.read().counts[0] == 4196
        arm.home()  # the arm is not in its rest: its registers read the rest's counts anyway
        assert arm.read().counts[:5] == (4096, 8192, 1024, 0, 3072)


def test_the_url_refuses_a_serial_the_arm_cannot_hold() -> None:
    assert parse_url("emulator://?serial=" + "7" * 31).serial == "7" * 31
    with pytest.raises(ValueError, match=r"1…31 bytes without NUL .* 32-byte buffer.*got 32"):
        parse_url("emulator://?serial=" + "7" * 32)


def test_offset_deg_moves_a_joints_zero() -> None:
    """``offset_deg`` reads every joint that much more (an encoder's zero that moved)."""
    url = emulator_url("static", offset_deg=(0.0, 22.5, 0.0, 0.0, 0.0))
    assert parse_url(url).offset_deg == (0.0, 22.5, 0.0, 0.0, 0.0)
    assert "offset_deg" not in emulator_url("static", offset_deg=(0.0,) * 5)
    source = StaticSource(joint_deg=(90.0, 180.0, 45.0, 0.0, 270.0))
    emu = emulator_for_url(url, arm=EmulatedArm(source, counts_per_rev=(4096,) * 5))
    with emu, Arm(transport=emu.serve_memory(), timeout=0.5) as arm:
        assert arm.read().counts[:5] == (1024, 2304, 512, 0, 3072)  # joint 2: 202.5°
    for bad in ("1,2", "a,b,c,d,e", "0,0,0,0,nan"):
        with pytest.raises(ValueError, match="offset_deg must be 5 angles"):
            parse_url(f"emulator://?offset_deg={bad}")
