"""Driver test helpers: fixture replay, a controllable joint source, a fake device."""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time
import tty
from collections.abc import Sequence
from pathlib import Path

from idcmm.driver import protocol as P
from idcmm.driver.events import Event, SignOnEcho
from idcmm.driver.transcript import DEVICE, HOST, Chunk, load_transcript

FIXTURES = Path(__file__).resolve().parents[2] / "protocol_fixtures"


def fixture(name: str) -> list[Chunk]:
    return load_transcript(FIXTURES / name)


def feed(conn: P.HostConnection | P.DeviceConnection, data: bytes, mode: str) -> list[Event]:
    """Feed ``data`` whole or byte by byte, draining events after every feed."""
    pieces = [data] if mode == "whole" else [data[i : i + 1] for i in range(len(data))]
    out: list[Event] = []
    for piece in pieces:
        conn.receive_data(piece)
        while (ev := conn.next_event()) is not P.NEED_DATA:
            out.append(ev)
    return out


def replay_host(
    chunks: Sequence[Chunk], mode: str, trailing: bytes = b""
) -> tuple[list[Event], P.HostConnection]:
    """The host's view of a transcript: requests through ``send``, replies parsed."""
    host = P.HostConnection()
    events: list[Event] = []
    for c in chunks:
        if c.direction == HOST:
            host.send(c.data)
        else:
            events += feed(host, c.data, mode)
    if trailing:
        events += feed(host, trailing, mode)
    return events, host


def replay_device(chunks: Sequence[Chunk], mode: str, trailing: bytes = b"") -> list[Event]:
    """The device's view: the host's bytes parsed as requests (sign-on accepted when echoed)."""
    device = P.DeviceConnection()
    events: list[Event] = []
    for c in chunks:
        if c.direction == HOST:
            events += feed(device, c.data, mode)
        elif c.data == P.SIGNON:
            device.accept_signon()
    if trailing:
        events += feed(device, trailing, mode)
    return events


class ControlledSource:
    """A joint source the test moves by hand (thread-safe enough: tuple swaps)."""

    def __init__(self, joint_deg: Sequence[float] = (10.0, 20.0, 30.0, 40.0, 50.0)) -> None:
        self.joint_deg = tuple(joint_deg)
        self.buttons = 0

    def sample(self, t: float) -> tuple[Sequence[float], int]:
        return self.joint_deg, self.buttons


class ReplayDevice:
    """A fake device on a pty that replays a transcript's device side.

    It waits for each host chunk (the bytes must match exactly), then writes
    the device chunks that follow. ``mismatch`` holds the first difference.
    """

    def __init__(self, chunks: Sequence[Chunk]) -> None:
        self.chunks = list(chunks)
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.mismatch: str | None = None
        self.consumed = 0  # chunks done
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        pending = bytearray()
        i = 0
        while not self._stop.is_set() and i < len(self.chunks):
            c = self.chunks[i]
            if c.direction == DEVICE:
                os.write(self.master, c.data)
                i += 1
                self.consumed = i
                continue
            while len(pending) < len(c.data) and not self._stop.is_set():
                r, _, _ = select.select([self.master], [], [], 0.05)
                if r:
                    pending += os.read(self.master, 4096)
            if self._stop.is_set():
                return
            got = bytes(pending[: len(c.data)])
            if got != c.data:
                self.mismatch = f"chunk {i}: expected {c.data.hex(' ')}, got {got.hex(' ')}"
                return
            del pending[: len(c.data)]
            i += 1
            self.consumed = i

    def wait_done(self, timeout: float = 5.0) -> None:
        deadline = time.monotonic() + timeout
        while self.consumed < len(self.chunks) and self.mismatch is None:
            if time.monotonic() > deadline:
                break
            time.sleep(0.01)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


def signed_on_host() -> P.HostConnection:
    """A host connection in session state, as after a successful sign-on."""
    host = P.HostConnection()
    host.send(P.signon_request())
    host.receive_data(P.SIGNON)
    assert isinstance(host.next_event(), SignOnEcho)
    host.send(P.begin_request())
    host.receive_data(b"MSCR\0")
    host.next_event()
    assert host.state is P.HostState.SESSION
    return host
