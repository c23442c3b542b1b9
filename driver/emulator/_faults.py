"""Fault injection on an emulated arm's line: what a bad cable or a power cut does.

Byte drops and bit flips are rates the emulator applies to its output; the
other faults are carried out on the emulator's own thread (``_call``), so they
never race its loop.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ._emulator import Emulator


class FaultInjector:
    """Line and device faults, safe to call from any thread.

    ``drop_rate`` and ``corrupt_rate`` are per output byte (a corrupted byte
    has one random bit flipped). The other faults run on the emulator's
    thread; the call returns once they have taken effect.
    """

    def __init__(self, emulator: Emulator) -> None:
        self._emulator = emulator
        self.drop_rate = 0.0
        self.corrupt_rate = 0.0
        self.stall_until = 0.0

    def garbage(self, n: int) -> None:
        """Write ``n`` random bytes onto the line now."""
        self._emulator._call("garbage", n)

    def write(self, data: bytes) -> None:
        """Write ``data`` onto the line now, paced like the device's bytes (hand-made damage)."""
        self._emulator._call("write", bytes(data))

    def stall(self, seconds: float) -> None:
        """The device stops answering (input swallowed, no output) for ``seconds``."""
        self.stall_until = time.monotonic() + seconds

    def unplug(self) -> None:
        """Pull the cable: the line closes (the pty and its link vanish)."""
        self._emulator._call("unplug")

    def replug(self) -> None:
        """Plug the cable back: a new pty (the link follows it) or the TCP port again."""
        self._emulator._call("replug")

    def power_cycle(self) -> None:
        """The arm loses power: session, stream and baud lock are gone."""
        self._emulator._call("power_cycle")
