"""The driver against a fake device on a pty that replays a recorded session byte for byte.

The fake device checks that the driver sends exactly the recorded bytes and
answers with exactly the recorded replies, so these tests pin the driver's
wire behaviour independently of the emulator's code.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from driver_helpers import ReplayDevice, fixture, replay_host

from idcmm.driver import protocol as P
from idcmm.driver.arm import Arm, JointReading
from idcmm.driver.errors import ArmTimeoutError
from idcmm.driver.protocol import StandardPacket
from idcmm.driver.transcript import DEVICE, HOST, Chunk


@pytest.fixture
def sampling() -> Iterator[ReplayDevice]:
    dev = ReplayDevice(fixture("emulator/sampling.txt"))
    yield dev
    dev.close()


@pytest.fixture
def streaming() -> Iterator[ReplayDevice]:
    # recorded at delay 10: the packets' timers 9 ticks (10 ms) apart, paced so again
    dev = ReplayDevice(fixture("emulator/streaming.txt"), gap_s=0.01)
    yield dev
    dev.close()


def _recorded_packets(name: str, header: int) -> list[StandardPacket]:
    events, _ = replay_host(fixture(name), "whole")
    return [e for e in events if isinstance(e, StandardPacket) and e.command == header]


def test_sampling_session_replays(sampling: ReplayDevice) -> None:
    arm = Arm(sampling.path, timeout=1.0)
    info = arm.open()
    assert (info.product_name, info.serial, info.comment) == (
        "MicroScribe3D",
        "40937",
        "Standard+Beta",
    )
    assert info.dh05 is not None and info.dh05.beta_raw == 3
    arm.home()
    readings = [arm.read() for _ in range(3)]
    arm.insert_marker(7)
    arm.close()
    sampling.wait_done()
    assert sampling.mismatch is None
    assert sampling.consumed == len(sampling.chunks)
    recorded = _recorded_packets("emulator/sampling.txt", 0xA3)
    assert [r.counts for r in readings] == [p.encoders for p in recorded]
    assert [r.t_device for r in readings] == [p.timer for p in recorded]
    assert readings[0].joint_deg == pytest.approx(
        (305.48583984375, 137.0654296875, 301.81640625, 0.17578125, 280.634765625)
    )


def test_streaming_session_replays(streaming: ReplayDevice) -> None:
    arm = Arm(streaming.path, timeout=1.0)
    arm.open()
    arm.start_stream(delay_ms=10)
    readings = [arm.next_event(1.0) for _ in range(5)]
    arm.stop_stream()
    arm.close()
    streaming.wait_done()
    assert streaming.mismatch is None
    assert streaming.consumed == len(streaming.chunks)
    recorded = _recorded_packets("emulator/streaming.txt", 0xA3)
    assert all(isinstance(r, JointReading) for r in readings)
    assert [r.t_device for r in readings] == [p.timer for p in recorded]  # type: ignore[union-attr]
    assert [r.seq for r in readings] == [1, 2, 3, 4, 5]  # type: ignore[union-attr]


def test_a_driver_that_deviates_is_caught(sampling: ReplayDevice) -> None:
    # the fake device is strict: a request the recording does not have is a mismatch
    arm = Arm(sampling.path, timeout=0.3)
    arm.open()
    with pytest.raises(ArmTimeoutError):  # the fake device stops answering
        arm.read()  # the recording expects HOME_POS (c2) here, not 0x23
    arm.close()
    sampling.wait_done(0.5)
    assert sampling.mismatch is not None and "expected c2, got 23" in sampling.mismatch


@pytest.mark.parametrize(
    "reply", ["c4", "c4 10"], ids=["echo alone (the manual)", "echo and a byte (the SDK's table)"]
)
def test_set_baud_is_accepted_with_or_without_a_byte_after_the_echo(reply: str) -> None:
    """HCI.md: the manual says the C4 echo is the only reply, the SDK's ``packet_size`` counts
    one data byte after it; no capture settles it. The driver drops whatever follows the
    echo when it switches (as the SDK, which reopens its port), so either keeps it in step."""
    chunks = fixture("emulator/sampling.txt")
    info = chunks[: next(i for i, c in enumerate(chunks) if c.data == bytes([P.HOME_POS]))]
    sample = next(c for c in chunks if c.direction == DEVICE and c.data[0] == 0xA3)
    dev = ReplayDevice(
        [
            *info,
            Chunk(HOST, P.set_baud_request(38400)),
            Chunk(DEVICE, bytes.fromhex(reply)),
            Chunk(HOST, b"\x23"),
            Chunk(DEVICE, sample.data),
            Chunk(HOST, bytes([P.END_SESSION])),
            Chunk(DEVICE, bytes([P.END_SESSION])),
        ]
    )
    try:
        arm = Arm(dev.path, timeout=1.0)
        arm.open()
        arm.change_baud(38400)
        assert arm.baudrate == 38400
        r = arm.read()
        arm.close()
        dev.wait_done()
        assert dev.mismatch is None and dev.consumed == len(dev.chunks)
        assert r.counts == (13903, 6238, 6868, 2, 3193, 8416) and r.t_device == 55
        assert arm.stats.decode_errors == 0
    finally:
        dev.close()
