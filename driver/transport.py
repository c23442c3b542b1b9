"""The serial line under the driver: the :class:`Transport` an arm reads, and pyserial's.

:class:`Transport` is what :class:`~.arm.Arm` asks of a line; it builds a
:class:`SerialTransport` for its URL unless it is handed one
(``Arm(transport=…)``, e.g. the in-memory line of :mod:`.memory`).

``serial.serial_for_url`` makes ``/dev/ttyUSB0``, a pseudo-terminal,
``socket://host:port``, ``emulator://`` and ``rfc2217://…`` one call, and
pyserial keeps doing what it is good at: opening and configuring the port.
Reading bypasses it where the port has a file descriptor. On a terminal (a
serial port, a pseudo-terminal) a wait of at least :data:`TTY_WAIT_S` is one
blocking ``os.read`` that the line discipline itself times out (termios
``VMIN = 0``, ``VTIME`` = 0.1 s): one system call per wake-up, which at line
rate is one per packet. Shorter waits, and descriptors that are not terminals
(``socket://``), take one ``poll`` then one ``os.read`` of everything there.
pyserial's own ``read`` would add an ``in_waiting`` ioctl and a ``select``
per wake-up. Short reads are normal; the codec reassembles.

Every pyserial or OS error becomes :class:`ArmConnectionError`, raised from the
original, because a port that fails mid-session means the cable (or the
emulator's pty) is gone. A port that cannot be opened says why: missing,
busy, or a permission problem (the ``dialout`` group).
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import select
import termios
import time
from typing import Protocol

import serial

from ._fd import READ_SIZE, hung_up, poll_read
from .errors import ArmConnectionError

log = logging.getLogger(__name__)

# ``emulator://`` URLs (see .urlhandler): pyserial imports <package>.protocol_<scheme>.
_HANDLERS = f"{__package__}.urlhandler"
if __package__ and _HANDLERS not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append(_HANDLERS)

#: Slice of a blocking wait on ports without a file descriptor (rfc2217://).
_FALLBACK_POLL = 0.02
_POLL_IN = select.POLLIN | select.POLLPRI
#: The line discipline's read timeout on a terminal (termios VTIME, in tenths of a
#: second: 0.1 s is its finest): how long one blocking read waits for a first byte.
TTY_WAIT_S = 0.1
#: An empty blocking read sooner than this was not a timeout: the line hung up.
_HANGUP_CHECK_S = TTY_WAIT_S / 2


class Transport(Protocol):
    """A byte pipe to the arm, owned by one thread.

    ``open()`` at ``baudrate`` (set it first); ``read(max_wait)`` waits up to
    that long for the first byte and returns everything there (``b""`` after
    the wait); a line that vanished raises
    :class:`~.errors.ArmConnectionError` from every method but ``close()``,
    which is idempotent and never raises.
    """

    url: str
    baudrate: int

    @property
    def is_open(self) -> bool: ...

    def open(self) -> None: ...

    def write(self, data: bytes) -> None: ...

    def read(self, max_wait: float) -> bytes: ...

    def flush_input(self) -> None: ...

    def set_baudrate(self, baudrate: int) -> None: ...

    def close(self) -> None: ...


def open_error(url: str, exc: BaseException) -> str:
    """Why ``url`` cannot be opened, in words an operator can act on."""
    code = getattr(exc, "errno", None)  # pyserial passes the OSError's errno first
    if code is None and exc.args and isinstance(exc.args[0], int):
        code = exc.args[0]
    if code in (errno.ENOENT, errno.ENODEV, errno.ENXIO):
        why = "no such port (is the arm plugged in? check the path)"
    elif code in (errno.EACCES, errno.EPERM):
        why = (
            "permission denied (add the user to the 'dialout' group: "
            "sudo usermod -aG dialout $USER, then log in again)"
        )
    elif code in (errno.EBUSY, errno.EAGAIN):
        why = "the port is busy (another program has it open)"
    else:
        why = str(exc)
    return f"cannot open {url!r}: {why}"


class SerialTransport:
    """A byte pipe to the arm; not thread-safe (one reader thread owns it)."""

    def __init__(self, url: str, *, baudrate: int, write_timeout: float = 2.0) -> None:
        self.url = url
        self.baudrate = baudrate
        self.write_timeout = write_timeout
        self._port: serial.Serial | None = None
        self._fd: int | None = None
        self._poll: select.poll | None = None
        self._tty = False  # reads block in the line discipline (VMIN 0, VTIME TTY_WAIT_S)

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def open(self) -> None:
        """Open the port 8N1 without flow control, as the arm's line has no handshake."""
        try:
            port = serial.serial_for_url(
                self.url,
                baudrate=self.baudrate,
                bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE,
                xonxoff=False,
                rtscts=False,
                dsrdtr=False,
                timeout=0,
                write_timeout=self.write_timeout,
                exclusive=True,  # a second program on the arm's line would garble both
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise ArmConnectionError(open_error(self.url, exc)) from exc
        self._port = port
        try:
            self._fd = port.fileno()
        except (AttributeError, NotImplementedError, OSError, serial.SerialException):
            self._fd = None
            port.timeout = _FALLBACK_POLL
        else:
            self._poll = select.poll()
            self._poll.register(self._fd, _POLL_IN)
            self._tty = self._make_tty_blocking()
        log.debug("opened %s at %d baud", self.url, self.baudrate)

    def _make_tty_blocking(self) -> bool:
        """On a terminal: blocking reads that time out after TTY_WAIT_S; False elsewhere.

        pyserial opens non-blocking with VMIN 1, VTIME 0 and rewrites the
        termios settings whenever it reconfigures (the baud rate): so this runs
        after opening and after every change.
        """
        fd = self._fd
        if fd is None or not os.isatty(fd):
            return False
        try:
            attrs = termios.tcgetattr(fd)
            attrs[6][termios.VMIN] = 0
            attrs[6][termios.VTIME] = round(TTY_WAIT_S * 10)
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
            os.set_blocking(fd, True)
        except (termios.error, OSError) as exc:
            log.debug("%s: reads stay poll + read (%s)", self.url, exc)
            return False
        return True

    def _require(self) -> serial.Serial:
        if self._port is None:
            raise ArmConnectionError(f"{self.url!r} is not open")
        return self._port

    def write(self, data: bytes) -> None:
        port = self._require()
        try:
            port.write(data)
        except (serial.SerialException, OSError) as exc:
            raise ArmConnectionError(f"writing to {self.url!r} failed: {exc}") from exc

    def read(self, max_wait: float) -> bytes:
        """What has arrived, waiting up to ``max_wait`` seconds for the first byte."""
        poll = self._poll
        if poll is None:
            return self._read_without_fd(max_wait)
        fd = self._fd
        assert fd is not None
        if self._tty and max_wait >= TTY_WAIT_S:
            return self._read_blocking(fd)
        return poll_read(self.url, fd, poll, max_wait)

    def _read_blocking(self, fd: int) -> bytes:
        """One read: what arrived, or nothing after TTY_WAIT_S; a hung-up line raises.

        A hung-up terminal reads empty at once instead of after the timeout;
        only then is ``poll`` asked (once, not per packet).
        """
        t0 = time.monotonic()
        try:
            data = os.read(fd, READ_SIZE)
        except OSError as exc:
            raise ArmConnectionError(f"reading {self.url!r} failed: {exc}") from exc
        if data or time.monotonic() - t0 >= _HANGUP_CHECK_S:
            return data
        assert self._poll is not None
        ready = self._poll.poll(0)
        if ready and ready[0][1] & (select.POLLHUP | select.POLLERR | select.POLLNVAL):
            raise hung_up(self.url, fd, ready[0][1], "reads nothing at once")
        return b""

    def _read_without_fd(self, max_wait: float) -> bytes:
        """Ports with no descriptor to wait on (rfc2217://): pyserial's reads, in short slices."""
        port = self._require()
        try:
            n = port.in_waiting
            if n:
                return port.read(n)
            if max_wait <= 0:
                return b""
            deadline = time.monotonic() + max_wait
            while True:
                first = port.read(1)
                if first or time.monotonic() >= deadline:
                    return first + port.read(port.in_waiting) if first else b""
        except (serial.SerialException, OSError, ValueError) as exc:
            raise ArmConnectionError(f"reading {self.url!r} failed: {exc}") from exc

    def flush_input(self) -> None:
        """Drop whatever the operating system has buffered from the arm."""
        port = self._require()
        try:
            port.reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            raise ArmConnectionError(f"flushing {self.url!r} failed: {exc}") from exc

    def set_baudrate(self, baudrate: int) -> None:
        port = self._require()
        try:
            port.baudrate = baudrate
        except (serial.SerialException, OSError, ValueError) as exc:
            raise ArmConnectionError(f"cannot set {self.url!r} to {baudrate} baud: {exc}") from exc
        self.baudrate = baudrate
        if self._tty:
            self._tty = self._make_tty_blocking()  # pyserial rewrote VMIN and VTIME

    def close(self) -> None:
        """Close the port; idempotent, never raises."""
        port, self._port, self._fd, self._poll = self._port, None, None, None
        self._tty = False
        if port is not None:
            with contextlib.suppress(Exception):
                port.close()
