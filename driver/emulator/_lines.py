"""The emulator's end of the line: a pseudo-terminal or a TCP port (or memory, :mod:`..memory`).

Each line offers the same small surface to the emulator's loop (:class:`Line`):
descriptors to wait on, ``on_readable(fd) -> bytes``, ``write(data)``, the
host's baud rate where the line knows it (a pty's termios settings), and
``close()``. A pty keeps
its own slave descriptor open so it survives the host closing and reopening it,
and can keep a symlink to the current slave (unplug/replug keeps one path).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import socket
import struct
import termios
import tty
from typing import Any, Protocol

#: termios speed constants -> baud, for every rate the platform names.
_TERMIOS_BAUD = {
    getattr(termios, f"B{r}"): r
    for r in (
        *(300, 600, 1200, 1800, 2400, 4800, 9600, 14400, 19200, 28800, 38400, 57600, 115200),
        *(230400, 460800, 500000, 576000, 921600, 1000000, 1152000, 1500000, 2000000),
    )
    if hasattr(termios, f"B{r}")
}
#: Linux's TCGETS2 (struct termios2, 44 bytes): the line's rate as a number, custom rates
#: (14 400, 28 800: pyserial sets them with BOTHER) included; c_ospeed at byte 40.
_TCGETS2 = 0x802C542A
_TERMIOS2 = struct.Struct("4I B 19B 2I")


def _tty_baud(fd: int) -> int | None:
    """The output rate a terminal is set to, or None if it cannot be read."""
    try:
        buf = bytearray(_TERMIOS2.size)
        fcntl.ioctl(fd, _TCGETS2, buf)
        rate = int(_TERMIOS2.unpack(buf)[-1])
        if rate:
            return rate
    except OSError:
        pass
    try:
        return _TERMIOS_BAUD.get(termios.tcgetattr(fd)[4])
    except termios.error:
        return None


class Line(Protocol):
    """What the emulator's loop asks of the line it serves."""

    @property
    def address(self) -> str:
        """The path or URL a host opens."""
        ...

    def read_fds(self) -> list[Any]: ...

    def on_readable(self, fd: Any) -> bytes: ...

    def write(self, data: bytes) -> None: ...

    def host_baud(self) -> int | None: ...

    def close(self) -> None: ...


class PtyLine:
    """A pseudo-terminal: the host opens the slave path; we hold the master."""

    def __init__(self, link: str | None) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.link = link
        if link:
            tmp = f"{link}.{os.getpid()}.tmp"
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            os.symlink(self.path, tmp)
            os.replace(tmp, link)

    @property
    def address(self) -> str:
        return self.link or self.path

    def read_fds(self) -> list[int]:
        return [self.master]

    def on_readable(self, fd: int) -> bytes:
        try:
            return os.read(self.master, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EIO:
                return b""
            raise

    def write(self, data: bytes) -> None:
        # nobody reading: the bytes are lost, as on an unplugged line
        with contextlib.suppress(OSError):
            os.write(self.master, data)

    def host_baud(self) -> int | None:
        return _tty_baud(self.slave)

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        if self.link:
            with contextlib.suppress(OSError):
                if os.readlink(self.link) == self.path:
                    os.unlink(self.link)


class TcpLine:
    """A TCP port for ``socket://``: one client at a time, a newer one replaces it."""

    def __init__(self, host: str, port: int) -> None:
        self.listener = socket.create_server((host, port), reuse_port=False)
        self.host, self.port = self.listener.getsockname()[:2]
        self.client: socket.socket | None = None

    @property
    def address(self) -> str:
        return f"socket://{self.host}:{self.port}"

    def read_fds(self) -> list[Any]:
        return [self.listener] + ([self.client] if self.client else [])

    def on_readable(self, fd: Any) -> bytes:
        if fd is self.listener:
            client, _ = self.listener.accept()
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            client.setblocking(False)
            self._drop_client()
            self.client = client
            return b""
        try:
            data: bytes = fd.recv(4096)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            data = b""
        if not data:
            self._drop_client()
        return data

    def write(self, data: bytes) -> None:
        if self.client is None:
            return
        with contextlib.suppress(BlockingIOError, OSError):
            self.client.send(data)

    def host_baud(self) -> int | None:
        return None

    def _drop_client(self) -> None:
        if self.client is not None:
            with contextlib.suppress(OSError):
                self.client.close()
            self.client = None

    def close(self) -> None:
        self._drop_client()
        with contextlib.suppress(OSError):
            self.listener.close()
