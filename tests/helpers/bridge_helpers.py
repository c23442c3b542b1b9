"""A daemon for the bridge tests: the real ``idcmmd run`` on an emulated arm that presses
the pedal every 1.5 s, a Zenoh session for the bridge under test, and a recorder of
what the daemon publishes (the reference the bridges' output is checked against)."""

from __future__ import annotations

import contextlib
import json
import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from daemon_helpers import Child, endpoint, free_port, idcmmd, session, wait_for

from idcmm.calibration.presets import load_preset
from idcmm.calibration.simulation.demo_arm import DemoArm
from idcmm.daemon.emulated import build_emulator
from idcmm.driver.emulator import Emulator

#: unique per test process: another run's daemon on the machine is not ours
ARM = f"bridge{os.getpid()}"


class Recorder:
    """Everything the daemon publishes under idcmm/<arm>/, in arrival order."""

    def __init__(self, sess: Any, arm: str) -> None:
        self.lock = threading.Lock()
        self.tips: list[dict] = []
        self.points: list[dict] = []
        self.statuses: list[dict] = []
        self._sub = sess.declare_subscriber(f"idcmm/{arm}/*", self._on)

    def _on(self, s: Any) -> None:
        leaf = str(s.key_expr).rsplit("/", 1)[-1]
        msg = json.loads(s.payload.to_bytes())
        with self.lock:
            {"tip": self.tips, "point": self.points, "status": self.statuses}[leaf].append(msg)

    def tips_at(self, t_ns: int, tol_ns: int = 1000) -> list[dict]:
        """The recorded tips whose ``t_ns`` is within ``tol_ns`` of ``t_ns`` (packets read
        in one go can share an arrival time, so there may be more than one)."""
        with self.lock:
            return [tip for tip in self.tips if abs(tip["t_ns"] - t_ns) <= tol_ns]

    def state(self) -> str | None:
        with self.lock:
            return self.statuses[-1]["state"] if self.statuses else None

    def close(self) -> None:
        self._sub.undeclare()


@dataclass
class Daemon:
    emu: Emulator
    child: Child
    zenoh_port: int
    recorder: Recorder
    sess: Any
    extra: dict = field(default_factory=dict)

    @property
    def endpoint(self) -> str:
        return endpoint(self.zenoh_port)


def fast_pedal_emulator() -> Emulator:
    """The paper arm, moving 0.5 s then still 1 s with a pedal press 0.4 s into the pause."""
    emu = build_emulator("paper", seed=5, baudrate=115200)
    emu.source = DemoArm(load_preset("paper-true"), seed=5, move_s=0.5, hold_s=1.0,
                         press_at_s=0.4, press_s=0.1)  # fmt: skip
    return emu


@contextlib.contextmanager
def running_daemon(tmp: Path, arm: str = ARM) -> Iterator[Daemon]:
    """``idcmmd run`` on a pseudo-terminal emulator, tips flowing; a session connected to it."""
    link = str(tmp / "microscribe")
    emu = fast_pedal_emulator()
    emu.serve_pty(link=link)
    port = free_port()
    child = idcmmd("run", "--port", link, "--calibration", "preset:paper-true",
                   "--arm", arm, "--listen", endpoint(port))  # fmt: skip
    try:
        with session(connect=[endpoint(port)]) as sess:
            rec = Recorder(sess, arm)
            wait_for(lambda: len(rec.tips) > 100, 30, what="tips from the daemon")
            yield Daemon(emu, child, port, rec, sess)
            rec.close()
    finally:
        rc = child.stop()
        emu.stop()
        assert rc == 0, child.stderr


class IgtlReader:
    """A TCP client that decodes every OpenIGTLink message with pyigtl's own classes.

    (pyigtl's ``OpenIGTLinkClient`` keeps only the newest message per device name,
    which is right for an application and wrong for counting.)
    """

    def __init__(self, port: int, *, read: bool = True, rcvbuf: int | None = None) -> None:
        import socket

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.connect(("127.0.0.1", port))
        self.messages: list[tuple[float, Any]] = []  # (monotonic arrival, message)
        self.lock = threading.Lock()
        self.closed = False
        self._thread = threading.Thread(target=self._run, daemon=True) if read else None
        if self._thread:
            self._thread.start()

    def _recv_exactly(self, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise EOFError
            buf += chunk
        return buf

    def _run(self) -> None:
        import time

        from pyigtl.messages import MessageBase

        try:
            while True:
                header = self._recv_exactly(MessageBase.IGTL_HEADER_SIZE)
                fields = MessageBase.parse_header(header)
                body = self._recv_exactly(fields["body_size"])
                msg = MessageBase.create_message(fields["message_type"])
                msg.unpack(fields, body)
                with self.lock:
                    self.messages.append((time.monotonic(), msg))
        except (EOFError, OSError):
            self.closed = True

    def of(self, kind: str, name: str | None = None) -> list[Any]:
        with self.lock:
            return [
                m
                for _, m in self.messages
                if m._message_type == kind and (name is None or m.device_name == name)
            ]

    def count_since(self, t0: float, kind: str = "TRANSFORM") -> int:
        with self.lock:
            return sum(1 for t, m in self.messages if t >= t0 and m._message_type == kind)

    def close(self) -> None:
        self.sock.close()
        if self._thread:
            self._thread.join(2)
