"""The progress display on a terminal and in logs, questions, and the home check."""

from __future__ import annotations

import io
import os
import select
import time

import pytest

from idcmm.daemon.bench.arms import check_homed
from idcmm.daemon.bench.display import Display, KeyInput
from idcmm.daemon.bench.engine import DeviceClock
from idcmm.daemon.bench.errors import GuideError
from idcmm.driver.arm import JointReading


def test_plain_lines_when_not_a_terminal():
    out = io.StringIO()
    d = Display(out)
    assert not d.tty
    d.status("location 1/45")
    d.status("location 1/45")  # unchanged: not repeated
    d.line("prompt")
    d.status("location 2/45")
    assert out.getvalue() == "location 1/45\nprompt\nlocation 2/45\n"


def _read_until(fd: int, text: str, timeout_s: float = 5.0) -> str:
    """What the pty delivers until ``text`` (the kernel passes it on in its own time)."""
    data = b""
    deadline = time.monotonic() + timeout_s
    while text.encode() not in data and time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.1)
        if ready:
            data += os.read(fd, 4096)
    return data.decode()


def test_status_rewritten_in_place_on_a_terminal():
    master, slave = os.openpty()
    try:
        with os.fdopen(slave, "w", closefd=True) as tty:
            d = Display(tty)
            assert d.tty
            d.status("location 1/45")
            d.status("location 2/45")
            d.line("prompt")
            tty.flush()
            data = _read_until(master, "prompt")
    finally:
        os.close(master)
    assert data.startswith("\r\x1b[Klocation 1/45\r\x1b[Klocation 2/45\r\x1b[Kprompt")


def test_questions_take_the_default_with_yes_or_at_end_of_input():
    out = io.StringIO()
    assert Display(out, assume_yes=True).ask("go on?", True)
    assert "(--yes)" in out.getvalue()
    assert not Display(io.StringIO(), answers=io.StringIO("n\n")).ask("go on?", True)
    assert Display(io.StringIO(), answers=io.StringIO("yes\n")).ask("go on?", False)
    assert Display(io.StringIO(), answers=io.StringIO("")).ask("go on?", True)
    assert not Display(io.StringIO(), answers=io.StringIO("\n")).ask("go on?", False)


def test_home_check_refuses_an_arm_never_homed():
    with pytest.raises(GuideError, match=r"never homed.*--home"):
        check_homed(None, Display(io.StringIO(), assume_yes=True), home_now=False, homed=False)  # type: ignore[arg-type]
    d = Display(io.StringIO(), answers=io.StringIO("n\n"))
    with pytest.raises(GuideError, match=r"not homed.*--home"):
        check_homed(None, d, home_now=False, homed=None)  # type: ignore[arg-type]
    check_homed(None, Display(io.StringIO(), assume_yes=True), home_now=False, homed=None)  # type: ignore[arg-type]


def test_keys_typed_on_the_terminal_reach_the_flow():
    master, slave = os.openpty()
    stream = os.fdopen(slave, "r")
    keys = KeyInput(stream)
    try:
        os.write(master, b"u\nQ\n")
        got = []
        deadline = time.monotonic() + 5
        while len(got) < 2 and time.monotonic() < deadline:
            key = keys.poll()
            if key is None:
                time.sleep(0.01)
            else:
                got.append(key)
        assert got == ["u", "q"]
    finally:
        keys.close()
        stream.close()
        os.close(master)
    assert KeyInput(io.StringIO("u\n")).poll() is None  # not a terminal: never read


def test_device_clock_unwraps_the_14_bit_timer():
    clock = DeviceClock()

    def reading(tick, t=100.0):
        return JointReading(1, t, tick, (0,) * 6, (0.0,) * 5, 0)

    assert clock(reading(16380)) == pytest.approx(16380 / 900)
    assert clock(reading(16383)) == pytest.approx(16383 / 900)
    assert clock(reading(2)) == pytest.approx((16384 + 2) / 900)  # wrapped once
    assert clock(reading(None, t=12.5)) == 12.5  # no timer: the host's stamp
