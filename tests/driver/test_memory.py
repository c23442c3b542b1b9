"""The in-memory line: the serial transport's read semantics, without a pty or pyserial."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest

from idcmm.driver.errors import ArmConnectionError
from idcmm.driver.memory import MemoryDeviceEnd, MemoryLine, MemoryTransport


@pytest.fixture
def line() -> MemoryLine:
    return MemoryLine("test")


@pytest.fixture
def ends(line: MemoryLine) -> Iterator[tuple[MemoryDeviceEnd, MemoryTransport]]:
    """The line plugged in (its device end) and opened by a host."""
    device = MemoryDeviceEnd(line)
    host = MemoryTransport(line)
    host.open()
    yield device, host
    host.close()
    device.close()


def test_bytes_cross_both_ways_and_a_read_takes_everything_there(
    ends: tuple[MemoryDeviceEnd, MemoryTransport],
) -> None:
    device, host = ends
    assert host.url == "memory://test" and host.is_open
    host.write(b"\xc5IMMC")
    (fd,) = device.read_fds()
    assert device.on_readable(fd) == b"\xc5IMMC"
    data = bytes(range(256)) * 12  # 3072 bytes: many packets in one wake-up
    device.write(data)
    assert host.read(0.5) == data
    assert host.read(0.0) == b""


def test_a_read_waits_as_long_as_asked_and_a_byte_ends_the_wait(
    ends: tuple[MemoryDeviceEnd, MemoryTransport],
) -> None:
    device, host = ends
    start = time.monotonic()
    assert host.read(0.1) == b""
    assert 0.09 <= time.monotonic() - start < 0.5
    writer = threading.Timer(0.03, device.write, (b"\xa3abc",))
    start = time.monotonic()
    writer.start()
    assert host.read(5.0) == b"\xa3abc"
    assert time.monotonic() - start < 1.0
    writer.join()


def test_flush_drops_what_has_arrived_and_the_baud_rate_reaches_the_device(
    line: MemoryLine,
) -> None:
    device = MemoryDeviceEnd(line)
    host = MemoryTransport(line, baudrate=9600)
    assert device.host_baud() is None  # no host yet
    host.open()
    try:
        assert device.host_baud() == 9600
        host.set_baudrate(38400)
        assert device.host_baud() == 38400 and host.baudrate == 38400
        device.write(b"stale")
        time.sleep(0.01)
        host.flush_input()
        assert host.read(0.0) == b""
    finally:
        host.close()
        device.close()


def test_unplugged_is_no_such_port_and_a_second_host_is_busy(line: MemoryLine) -> None:
    host = MemoryTransport(line)
    with pytest.raises(ArmConnectionError, match=r"cannot open 'memory://test': no such port"):
        host.open()
    device = MemoryDeviceEnd(line)
    host.open()
    try:
        with pytest.raises(ArmConnectionError, match="the port is busy"):
            MemoryTransport(line).open()
    finally:
        host.close()
    # closing the host's end keeps the line: bytes written meanwhile are still there
    device.write(b"kept")
    host.open()
    assert host.read(0.5) == b"kept"
    host.close()
    host.close()  # idempotent
    device.close()


def test_the_device_end_gone_is_a_disconnect_for_reads_and_writes(line: MemoryLine) -> None:
    device = MemoryDeviceEnd(line)
    host = MemoryTransport(line)
    host.open()
    device.close()  # the cable pulled
    assert not line.plugged
    with pytest.raises(ArmConnectionError, match="disconnected") as err:
        host.read(5.0)
    assert err.value.__cause__ is not None
    with pytest.raises(ArmConnectionError, match="writing to 'memory://test' failed"):
        host.write(b"x")
    host.close()
    # plugged back in: a new cable that the next open finds
    device = MemoryDeviceEnd(line)
    host.open()
    device.write(b"back")
    assert host.read(0.5) == b"back"
    host.close()
    device.close()
    with pytest.raises(ArmConnectionError, match="is not open"):
        host.read(0.0)
