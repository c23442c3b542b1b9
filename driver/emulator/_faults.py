"""Fault injection on an emulated arm's line: what a bad cable or a power cut does.

Byte drops and bit flips are rates the emulator applies to its output, and a
stall a time it looks at; the other faults are callables submitted to the
emulator's own thread (:meth:`FaultTarget.submit`), so they never race its
loop. The injector knows the emulator only through :class:`FaultTarget`.
"""

from __future__ import annotations

import enum
import random
import time
from collections.abc import Callable
from typing import Protocol


class Fault(enum.Enum):
    """The kinds of fault an emulated line can suffer (the soak's schedule draws from them)."""

    UNPLUG = "unplug"  # the cable pulled for a while, then plugged back
    POWER_CYCLE = "power_cycle"
    GARBAGE = "garbage"  # a burst of random bytes
    DROP = "drop"  # an episode of dropped output bytes
    CORRUPT = "corrupt"  # an episode of output bytes with one bit flipped
    STALL = "stall"  # the device answers nothing for a while


class FaultTarget(Protocol):
    """What faults act on: the emulator, seen from the injector."""

    def submit(self, action: Callable[[], object], what: str) -> None:
        """Run ``action`` on the emulator's thread; return once it has run."""
        ...

    def send(self, data: bytes) -> float:
        """Write ``data`` onto the line, paced like the device's own bytes."""
        ...

    def unplug_line(self) -> None: ...

    def replug_line(self) -> None: ...

    def power_cycle(self) -> None: ...


class FaultInjector:
    """Line and device faults, safe to call from any thread.

    ``drop_rate`` and ``corrupt_rate`` are per output byte (a corrupted byte
    has one random bit flipped). The other faults run on the emulator's
    thread; the call returns once they have taken effect.
    """

    def __init__(self, target: FaultTarget, rng: random.Random) -> None:
        self._target = target
        self._rng = rng
        self.drop_rate = 0.0
        self.corrupt_rate = 0.0
        self.stall_until = 0.0

    def set_rate(self, fault: Fault, rate: float) -> None:
        """The per-byte rate of a byte fault (``Fault.DROP`` or ``Fault.CORRUPT``); 0 ends it."""
        if fault is Fault.DROP:
            self.drop_rate = rate
        elif fault is Fault.CORRUPT:
            self.corrupt_rate = rate
        else:
            raise ValueError(f"{fault} has no rate; only DROP and CORRUPT do")

    def garbage(self, n: int) -> None:
        """Write ``n`` random bytes onto the line now."""
        target, rng = self._target, self._rng
        target.submit(lambda: target.send(bytes(rng.randrange(256) for _ in range(n))), "garbage")

    def write(self, data: bytes) -> None:
        """Write ``data`` onto the line now, paced like the device's bytes (hand-made damage)."""
        target, data = self._target, bytes(data)
        target.submit(lambda: target.send(data), "write")

    def stall(self, seconds: float) -> None:
        """The device stops answering (input swallowed, no output) for ``seconds``."""
        self.stall_until = time.monotonic() + seconds

    def stalled(self, now: float) -> bool:
        return now < self.stall_until

    def unplug(self) -> None:
        """Pull the cable: the line closes (the pty and its link vanish)."""
        self._target.submit(self._target.unplug_line, "unplug")

    def replug(self) -> None:
        """Plug the cable back: a new pty (the link follows it) or the TCP port again."""
        self._target.submit(self._target.replug_line, "replug")

    def power_cycle(self) -> None:
        """The arm loses power: session, stream and baud lock are gone."""
        self._target.submit(self._target.power_cycle, "power_cycle")

    def damage(self, data: bytes) -> bytes:
        """``data`` as the line delivers it under the current drop and corrupt rates."""
        drop, corrupt = self.drop_rate, self.corrupt_rate
        if not (drop or corrupt):
            return data
        out = bytearray()
        rnd, bit = self._rng.random, self._rng.randrange
        for b in data:
            if drop and rnd() < drop:
                continue
            if corrupt and rnd() < corrupt:
                b ^= 1 << bit(8)
            out.append(b)
        return bytes(out)


__all__ = ["Fault", "FaultInjector", "FaultTarget"]
