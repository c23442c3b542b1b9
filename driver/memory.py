"""An in-memory line: a pair of byte pipes in one process, for an arm that needs no real port.

python-can's ``virtual`` bus, for a serial line: :class:`MemoryLine` is the
cable, :class:`MemoryTransport` the host's end (what :class:`~.arm.Arm` reads
and writes, injected as ``Arm(transport=…)``), :class:`MemoryDeviceEnd` the
device's end (what an emulator serves: ``Emulator.serve_memory()``). No pty,
no termios, no pyserial: the tests that are about the protocol, the session
or the emulator run on it; the ones about the line itself (termios, baud
changes on a terminal, hang-up, pyserial URLs) keep a real pseudo-terminal.

It keeps the read semantics of :class:`~.transport.SerialTransport`: a read
waits up to ``max_wait`` for the first byte and returns everything there; a
line whose device end is gone (unplugged) reads as disconnected, and writing
to it fails, both as :class:`~.errors.ArmConnectionError`. The host's baud
rate is recorded on the line, where the device end reads it (as an emulator
reads a pty's termios). Closing the host's end keeps the pipes, as a pty's
slave stays open: the next ``open()`` finds the line as it was.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading

from ._fd import READ_SIZE, poll_read
from .errors import ArmConnectionError


class _Pipes:
    """One plugged-in cable: two pipes, each end owning its two descriptors."""

    def __init__(self) -> None:
        self.host_r, self.dev_w = os.pipe()  # device → host
        self.dev_r, self.host_w = os.pipe()  # host → device
        for fd in (self.host_r, self.dev_w, self.dev_r, self.host_w):
            os.set_blocking(fd, False)
        self.host_held = False  # a host end has it open
        self.unplugged = False

    def close_host(self) -> None:
        for fd in (self.host_r, self.host_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def close_device(self) -> None:
        for fd in (self.dev_r, self.dev_w):
            with contextlib.suppress(OSError):
                os.close(fd)


class MemoryLine:
    """The cable between a :class:`MemoryTransport` and a :class:`MemoryDeviceEnd`.

    Plugged while a device end is open on it; ``baudrate`` is the host's rate
    (None until a host opened it).
    """

    def __init__(self, name: str = "emulator") -> None:
        self.name = name
        self.baudrate: int | None = None
        self._lock = threading.Lock()
        self._pipes: _Pipes | None = None

    @property
    def url(self) -> str:
        return f"memory://{self.name}"

    @property
    def plugged(self) -> bool:
        return self._pipes is not None

    def _plug(self) -> _Pipes:
        with self._lock:
            if self._pipes is not None:
                raise RuntimeError(f"{self.url} has a device end already")
            self._pipes = pipes = _Pipes()
        return pipes

    def _unplug(self, pipes: _Pipes) -> None:
        with self._lock:
            pipes.unplugged = True
            pipes.close_device()
            if not pipes.host_held:
                pipes.close_host()
            if self._pipes is pipes:
                self._pipes = None

    def _take(self) -> _Pipes:
        with self._lock:
            pipes = self._pipes
            if pipes is None:
                raise ArmConnectionError(f"cannot open {self.url!r}: no such port (unplugged)")
            if pipes.host_held:
                raise ArmConnectionError(
                    f"cannot open {self.url!r}: the port is busy (another program has it open)"
                )
            pipes.host_held = True
        return pipes

    def _release(self, pipes: _Pipes) -> None:
        with self._lock:
            pipes.host_held = False
            if pipes.unplugged:
                pipes.close_host()


class MemoryTransport:
    """The host's end of a :class:`MemoryLine`, with the serial transport's methods."""

    def __init__(self, line: MemoryLine, *, baudrate: int = 115200) -> None:
        self.line = line
        self.url = line.url
        self.baudrate = baudrate
        self._pipes: _Pipes | None = None

    @property
    def is_open(self) -> bool:
        return self._pipes is not None

    def open(self) -> None:
        if self._pipes is not None:
            raise ArmConnectionError(f"{self.url!r} is already open")
        self._pipes = self.line._take()
        self.line.baudrate = self.baudrate

    def _require(self) -> _Pipes:
        if self._pipes is None:
            raise ArmConnectionError(f"{self.url!r} is not open")
        return self._pipes

    def write(self, data: bytes) -> None:
        pipes = self._require()
        view = memoryview(data)
        try:
            while view:
                view = view[os.write(pipes.host_w, view) :]
        except BlockingIOError as exc:
            raise ArmConnectionError(f"writing to {self.url!r} failed: the line is full") from exc
        except OSError as exc:  # EPIPE: the device end is gone
            raise ArmConnectionError(f"writing to {self.url!r} failed: {exc}") from exc

    def read(self, max_wait: float) -> bytes:
        """What has arrived, waiting up to ``max_wait`` seconds for the first byte."""
        fd = self._require().host_r
        poll = select.poll()
        poll.register(fd, select.POLLIN)
        return poll_read(self.url, fd, poll, max_wait)

    def flush_input(self) -> None:
        """Drop whatever has arrived and not been read."""
        fd = self._require().host_r
        with contextlib.suppress(BlockingIOError, OSError):
            while os.read(fd, READ_SIZE):
                pass

    def set_baudrate(self, baudrate: int) -> None:
        self._require()
        self.baudrate = baudrate
        self.line.baudrate = baudrate

    def close(self) -> None:
        """Let go of the line (it stays plugged); idempotent, never raises."""
        pipes, self._pipes = self._pipes, None
        if pipes is not None:
            self.line._release(pipes)


class MemoryDeviceEnd:
    """The device's end of a :class:`MemoryLine`: plugs it in, and unplugs it on ``close()``.

    It offers what an emulator's loop asks of a line (descriptors to wait on,
    ``on_readable``, ``write``, the host's baud rate, ``close``).
    """

    def __init__(self, line: MemoryLine) -> None:
        self.line = line
        self._pipes = line._plug()

    @property
    def address(self) -> str:
        return self.line.url

    def read_fds(self) -> list[int]:
        return [self._pipes.dev_r]

    def on_readable(self, fd: int) -> bytes:
        try:
            return os.read(self._pipes.dev_r, 4096)
        except (BlockingIOError, OSError):
            return b""

    def write(self, data: bytes) -> None:
        # nobody reading, or the host's buffer full: the bytes are lost, as on a real line
        with contextlib.suppress(OSError):
            os.write(self._pipes.dev_w, data)

    def host_baud(self) -> int | None:
        return self.line.baudrate

    def close(self) -> None:
        self.line._unplug(self._pipes)


__all__ = ["MemoryDeviceEnd", "MemoryLine", "MemoryTransport"]
