"""sd_notify(3) in a few lines: one datagram to ``$NOTIFY_SOCKET``.

systemd's ``Type=notify`` waits for ``READY=1`` and, with ``WatchdogSec=``,
restarts the service when ``WATCHDOG=1`` stops arriving. The protocol is a
``KEY=VALUE`` text datagram on a Unix socket whose path is in the
environment; a leading ``@`` names an abstract socket (a NUL byte on the
wire). Outside systemd there is no socket and every call is a no-op, so the
daemon calls these unconditionally.
"""

from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger(__name__)


class Notifier:
    """A connected datagram socket to the service manager, or nothing."""

    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self._sock: socket.socket | None = None
        path = env.get("NOTIFY_SOCKET", "")
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        #: Seconds between watchdog pings (half of WatchdogSec), or None when
        #: no watchdog is asked for this process.
        self.watchdog_interval: float | None = None
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_interval = int(usec) / 2e6
        if not path:
            return
        address = "\0" + path[1:] if path.startswith("@") else path
        # Non-blocking: a manager that stops reading (its queue holds ~10 datagrams)
        # must cost a notification, never a hung reading loop.
        sock = socket.socket(
            socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK
        )
        try:
            sock.connect(address)
        except OSError as exc:
            sock.close()
            log.warning("NOTIFY_SOCKET %s unusable: %s", path, exc)
            return
        self._sock = sock

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *fields: str) -> bool:
        """Send ``KEY=VALUE`` fields in one datagram; False if there is no manager or it failed."""
        if self._sock is None:
            return False
        try:
            self._sock.send("\n".join(fields).encode())
        except OSError as exc:
            log.debug("sd_notify failed: %s", exc)
            return False
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
