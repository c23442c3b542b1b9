"""Device faults: typed errors, and closing and opening again brings it back.

A pulled cable is about the line (a pty that hangs up, a TCP port that
closes), so it runs on both, and on the in-memory line; the device's own
faults (power cycle, stall, damaged bytes) on the in-memory line.

The driver has no reconnect loop of its own (the daemon's policy is the one);
:func:`reopen` is what an owner does after a fault: close, open, restart the
stream it had.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from idcmm.driver.arm import Arm, JointReading
from idcmm.driver.emulator import Emulator, Fault, PacketRecord
from idcmm.driver.errors import (
    ArmConnectionError,
    ArmError,
    ArmResetError,
    ArmTimeoutError,
)


@pytest.fixture
def link(tmp_path: Path) -> str:
    return str(tmp_path / "microscribe")


@pytest.fixture
def pty_arm(emulator: Emulator, link: str, open_arm: Callable[..., Arm]) -> Arm:
    emulator.serve_pty(link)
    return open_arm(link, timeout=0.3)


@pytest.fixture
def arm(emulator: Emulator, open_arm: Callable[..., Arm]) -> Arm:
    return open_arm(transport=emulator.serve_memory(), timeout=0.3)


def reopen(arm: Arm) -> None:
    """Close, open again and resume the stream that was running (an owner's recovery)."""
    stream = arm.stream_settings
    arm.close()
    arm.open()
    if stream is not None:
        arm.start_stream(stream)


def _until_error(arm: Arm, limit: float = 5.0) -> ArmError:
    t0 = time.monotonic()
    while time.monotonic() - t0 < limit:
        try:
            arm.next_event(0.2)
        except ArmError as exc:
            return exc
    raise AssertionError("no error raised")


def test_unplug_is_a_connection_error_and_open_again_after_replug(
    pty_arm: Arm, emulator: Emulator, link: str
) -> None:
    arm = pty_arm
    arm.start_stream()
    assert isinstance(arm.next_event(0.5), JointReading)
    emulator.faults.unplug()
    assert not Path(link).exists()  # the pty and its link are gone
    err = _until_error(arm)
    assert isinstance(err, ArmConnectionError)
    assert err.__cause__ is not None
    stream = arm.stream_settings
    arm.close()
    with pytest.raises(ArmConnectionError, match=r"cannot open .*: no such port"):
        arm.open()
    emulator.faults.replug()
    info = arm.open()
    assert info.serial == "40937"
    assert stream is not None
    arm.start_stream(stream)
    assert isinstance(arm.next_event(0.5), JointReading)


def test_unplugging_the_memory_line_is_a_connection_error_until_replugged(
    arm: Arm, emulator: Emulator
) -> None:
    arm.start_stream()
    assert isinstance(arm.next_event(0.5), JointReading)
    emulator.faults.unplug()
    err = _until_error(arm)
    assert isinstance(err, ArmConnectionError) and "disconnected" in str(err)
    stream = arm.stream_settings
    arm.close()
    with pytest.raises(ArmConnectionError, match=r"cannot open 'memory://.*': no such port"):
        arm.open()
    emulator.faults.replug()
    assert arm.open().serial == "40937"
    assert stream is not None
    arm.start_stream(stream)
    assert isinstance(arm.next_event(0.5), JointReading)


def test_power_cycle_is_a_reset_error_then_re_signon(arm: Arm, emulator: Emulator) -> None:
    arm.start_stream()
    assert isinstance(arm.next_event(0.5), JointReading)
    emulator.faults.power_cycle()
    err = _until_error(arm)
    assert isinstance(err, ArmResetError)
    assert "power-cycled" in str(err)
    reopen(arm)
    assert isinstance(arm.next_event(0.5), JointReading)


def test_power_cycle_during_single_samples(arm: Arm, emulator: Emulator) -> None:
    arm.read()
    emulator.faults.power_cycle()
    with pytest.raises(ArmResetError):
        arm.read()
    reopen(arm)
    assert arm.read().counts[5] == 8416


def test_stall_is_a_timeout_error(arm: Arm, emulator: Emulator) -> None:
    arm.read()
    emulator.faults.stall(1.5)
    with pytest.raises(ArmTimeoutError, match="stopped answering") as err:
        arm.read()
    assert isinstance(err.value, TimeoutError)
    time.sleep(1.0)
    reopen(arm)
    assert isinstance(arm.read(), JointReading)


def test_stalled_stream_is_a_timeout_error(arm: Arm, emulator: Emulator) -> None:
    arm.start_stream()
    arm.next_event(0.5)
    emulator.faults.stall(1.2)
    assert isinstance(_until_error(arm), ArmTimeoutError)


def test_garbage_and_corruption_are_counted_and_survived(
    arm: Arm, emulator: Emulator, journal: list[PacketRecord]
) -> None:
    arm.start_stream()
    arm.next_event(0.5)
    emulator.faults.corrupt_rate = 0.002
    emulator.faults.drop_rate = 0.002
    for _ in range(5):
        emulator.faults.garbage(40)
    readings = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.0:
        ev = arm.next_event(0.5)
        if isinstance(ev, JointReading):
            readings.append(ev)
    t1 = time.monotonic()
    emulator.faults.corrupt_rate = emulator.faults.drop_rate = 0.0
    assert arm.stats.decode_errors > 0
    # most packets still arrive: of those written in the second (fewer than 720 when the
    # machine is busy, the emulator's thread starved too), a few lost to the damage
    written = sum(t0 <= rec.t_written < t1 for rec in journal)
    assert written > 200 and len(readings) > 0.7 * written
    sent = {rec.counts for rec in journal}
    # a corrupted byte keeps bit 7 clear half the time: such packets decode to other counts.
    # Everything else the driver reports was sent.
    genuine = [r for r in readings if r.counts in sent]
    assert len(genuine) >= 0.9 * len(readings)
    arm.stop_stream()
    assert arm.read().counts == journal[-1].counts


def test_change_triggered_keepalive_detects_a_dead_device(arm: Arm, emulator: Emulator) -> None:
    arm.start_stream(min_change_counts=50)
    assert arm.next_event(0.3) is None
    assert arm.next_event(0.4) is None  # past 2 x timeout: a marker round trip, stream restarted
    assert arm.streaming
    emulator.faults.power_cycle()
    assert isinstance(_until_error(arm), ArmResetError)
    reopen(arm)
    assert arm.streaming
    assert arm.next_event(0.2) is None  # change-triggered again: still arm, no packets


def test_tcp_unplug_and_replug(emulator: Emulator) -> None:
    host, port = emulator.serve_tcp()
    arm = Arm(f"socket://{host}:{port}", timeout=0.3)
    arm.open()
    try:
        arm.start_stream()
        assert isinstance(arm.next_event(0.5), JointReading)
        emulator.faults.unplug()
        assert isinstance(_until_error(arm), ArmConnectionError)
        emulator.faults.replug()
        reopen(arm)
        assert isinstance(arm.next_event(0.5), JointReading)
    finally:
        arm.close()


def test_faults_are_callables_run_on_the_emulator_s_thread(emulator: Emulator) -> None:
    with pytest.raises(RuntimeError, match="not serving"):
        emulator.submit(lambda: None, "anything")
    emulator.serve_memory()
    ran: list[str] = []
    emulator.submit(lambda: ran.append(threading.current_thread().name), "a test's action")
    assert ran == ["idcmm-emulator"]  # carried out before submit returned, on the loop's thread
    f = emulator.faults
    f.set_rate(Fault.CORRUPT, 0.5)
    f.set_rate(Fault.DROP, 0.25)
    assert (f.corrupt_rate, f.drop_rate) == (0.5, 0.25)
    with pytest.raises(ValueError, match="only DROP and CORRUPT"):
        f.set_rate(Fault.STALL, 1.0)
    f.set_rate(Fault.DROP, 0.0)
    f.set_rate(Fault.CORRUPT, 0.0)
    assert f.damage(b"\x83abc") == b"\x83abc"  # no rates: the bytes as they were
    assert [k.value for k in Fault] == [
        "unplug",
        "power_cycle",
        "garbage",
        "drop",
        "corrupt",
        "stall",
    ]


def test_a_corrupting_line_flips_one_bit_per_damaged_byte(emulator: Emulator) -> None:
    f = emulator.faults
    f.set_rate(Fault.CORRUPT, 1.0)
    data = bytes(range(200))
    damaged = f.damage(data)
    assert len(damaged) == len(data)
    assert all(bin(a ^ b).count("1") == 1 for a, b in zip(data, damaged, strict=True))
    f.set_rate(Fault.CORRUPT, 0.0)
    f.set_rate(Fault.DROP, 1.0)
    assert f.damage(data) == b""
