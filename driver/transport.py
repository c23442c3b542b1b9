"""The serial line under the driver: one pyserial port opened by URL.

``serial.serial_for_url`` makes ``/dev/ttyUSB0``, a pseudo-terminal,
``socket://host:port`` and ``rfc2217://…`` one call. The port is opened
non-blocking; :meth:`SerialTransport.read` waits with ``select`` on the port's
file descriptor for exactly as long as asked (reconfiguring pyserial's timeout
would cost a ``tcsetattr`` per call) and returns what has arrived, which may be
nothing or several packets: short reads are normal, the codec reassembles.

Every pyserial or OS error becomes :class:`ArmConnectionError`, raised from the
original, because a port that fails mid-session means the cable (or the
emulator's pty) is gone.
"""

from __future__ import annotations

import contextlib
import logging
import select
import time

import serial

from .errors import ArmConnectionError

log = logging.getLogger(__name__)

# ``emulator://`` URLs (see .urlhandler): pyserial imports <package>.protocol_<scheme>.
_HANDLERS = f"{__package__}.urlhandler"
if __package__ and _HANDLERS not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append(_HANDLERS)

#: Slice of a blocking wait on ports without a file descriptor (rfc2217://).
_FALLBACK_POLL = 0.02


class SerialTransport:
    """A byte pipe to the arm; not thread-safe (one reader thread owns it)."""

    def __init__(self, url: str, *, baudrate: int, write_timeout: float = 2.0) -> None:
        self.url = url
        self.baudrate = baudrate
        self.write_timeout = write_timeout
        self._port: serial.SerialBase | None = None
        self._fd: int | None = None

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
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise ArmConnectionError(f"cannot open {self.url!r}: {exc}") from exc
        self._port = port
        try:
            self._fd = port.fileno()
        except (AttributeError, NotImplementedError, OSError, serial.SerialException):
            self._fd = None
            port.timeout = _FALLBACK_POLL
        log.debug("opened %s at %d baud", self.url, self.baudrate)

    def _require(self) -> serial.SerialBase:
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
        port = self._require()
        try:
            n = port.in_waiting
            if n:
                return port.read(n)
            if max_wait <= 0:
                return b""
            if self._fd is None:  # no descriptor to wait on: poll in short slices
                deadline = time.monotonic() + max_wait
                while True:
                    first = port.read(1)
                    if first or time.monotonic() >= deadline:
                        return first + port.read(port.in_waiting) if first else b""
            ready, _, _ = select.select([self._fd], [], [], max_wait)
            if not ready:
                return b""
            data = port.read(port.in_waiting or 1)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise ArmConnectionError(f"reading {self.url!r} failed: {exc}") from exc
        if not data:
            # select said readable but nothing came: a hung-up pty or a closed socket
            raise ArmConnectionError(f"{self.url!r} reports data but returned none (disconnected)")
        return data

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

    def close(self) -> None:
        """Close the port; idempotent, never raises."""
        port, self._port, self._fd = self._port, None, None
        if port is not None:
            with contextlib.suppress(Exception):
                port.close()
