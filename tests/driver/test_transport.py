"""The serial transport: reads that take everything there is, and ports that cannot be opened."""

from __future__ import annotations

import errno
import os
import time
from pathlib import Path

import pytest
import serial

from idcmm.driver.errors import ArmConnectionError
from idcmm.driver.transport import SerialTransport, open_error


def test_missing_port_says_so(tmp_path: Path) -> None:
    t = SerialTransport(str(tmp_path / "ttyUSB9"), baudrate=115200)
    with pytest.raises(ArmConnectionError, match=r"cannot open .*ttyUSB9'?: no such port"):
        t.open()


def test_busy_port_says_so() -> None:
    master, slave = os.openpty()
    path = os.ttyname(slave)
    first = SerialTransport(path, baudrate=115200)
    first.open()
    try:
        with pytest.raises(ArmConnectionError, match="busy \\(another program has it open\\)"):
            SerialTransport(path, baudrate=115200).open()
    finally:
        first.close()
        os.close(master)
        os.close(slave)


def test_permission_problem_names_the_dialout_group() -> None:
    # the tests run as whoever they run as (root ignores modes): the message from
    # pyserial's own exception for EACCES, as it raises it
    exc = serial.SerialException(errno.EACCES, "could not open port /dev/ttyUSB0: [Errno 13]")
    assert "'dialout' group" in open_error("/dev/ttyUSB0", exc)
    assert "permission denied" in open_error("/dev/ttyUSB0", PermissionError(errno.EACCES, "x"))


def test_one_read_takes_everything_that_has_arrived() -> None:
    master, slave = os.openpty()
    t = SerialTransport(os.ttyname(slave), baudrate=115200)
    t.open()
    try:
        assert t.read(0.0) == b""
        data = bytes(range(256)) * 12  # 3072 bytes: many packets in one wake-up
        os.write(master, data)
        time.sleep(0.05)
        assert t.read(0.5) == data
        start = time.monotonic()
        assert t.read(0.1) == b""  # nothing there: waits as long as asked
        assert time.monotonic() - start >= 0.09
    finally:
        t.close()
        os.close(master)
        os.close(slave)


def test_on_a_terminal_a_long_wait_is_one_blocking_read_that_never_outlasts_it() -> None:
    import termios
    import threading

    master, slave = os.openpty()
    t = SerialTransport(os.ttyname(slave), baudrate=115200)
    t.open()
    try:
        fd = t._port.fileno()  # type: ignore[union-attr]
        cc = termios.tcgetattr(fd)[6]
        assert os.get_blocking(fd) and cc[termios.VMIN] == 0 and cc[termios.VTIME] == 1
        # a byte written while the read waits ends the wait at once, not at the timeout
        writer = threading.Timer(0.03, os.write, (master, b"\xa3abc"))
        start = time.monotonic()
        writer.start()
        assert t.read(5.0) == b"\xa3abc"
        assert time.monotonic() - start < 0.09
        # nothing comes: the read returns empty after the line discipline's 0.1 s,
        # however long the caller allows (the caller decides whether to wait on)
        start = time.monotonic()
        assert t.read(5.0) == b""
        assert 0.08 <= time.monotonic() - start < 0.5
        # pyserial rewrites VMIN/VTIME when the baud rate changes: set again
        t.set_baudrate(9600)
        cc = termios.tcgetattr(fd)[6]
        assert cc[termios.VMIN] == 0 and cc[termios.VTIME] == 1
        # the far end gone (the pty's master closed): reported, not an endless empty read
        os.close(master)
        master = -1
        with pytest.raises(ArmConnectionError):
            t.read(5.0)
    finally:
        t.close()
        if master >= 0:
            os.close(master)
        os.close(slave)
