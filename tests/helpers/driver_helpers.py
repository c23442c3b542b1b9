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
from idcmm.driver.protocol import Event, SignOnEcho
from idcmm.driver.transcript import DEVICE, HOST, Chunk, load_transcript

FIXTURES = Path(__file__).resolve().parents[2] / "protocol_fixtures"


def fixture(name: str) -> list[Chunk]:
    return load_transcript(FIXTURES / name)


def feed(conn: P.Connection, data: bytes, mode: str) -> list[Event]:
    """Feed ``data`` whole or byte by byte, draining events after every feed."""
    pieces = [data] if mode == "whole" else [data[i : i + 1] for i in range(len(data))]
    out: list[Event] = []
    for piece in pieces:
        conn.receive_data(piece)
        while (ev := conn.next_event()) is not P.NEED_DATA:
            out.append(ev)
    return out


def replay(
    chunks: Sequence[Chunk], mode: str, trailing: bytes = b""
) -> tuple[list[Event], list[Event], P.Connection]:
    """Both ends of a transcript at once: (the host's events, the device's events, the host).

    The device's connection parses the host's bytes into requests, which the
    host's connection then sends (so it knows which replies to expect); the
    host parses the device's bytes into replies, which the device's connection
    then sends (so it moves through the same states). Nothing is re-parsed:
    each side's events are the other side's input.
    """
    host, device = P.Connection(P.HOST), P.Connection(P.DEVICE)
    host_events: list[Event] = []
    device_events: list[Event] = []
    for c in chunks:
        if c.direction == HOST:
            requests = feed(device, c.data, mode)
            device_events += requests
            for ev in requests:
                host.send(ev)
        else:
            replies = feed(host, c.data, mode)
            host_events += replies
            for ev in replies:
                if not isinstance(ev, P.ReplyError):
                    device.send(ev)
    if trailing:
        host_events += feed(host, trailing, mode)
        device_events += feed(device, trailing, mode)
    return host_events, device_events, host


def replay_host(
    chunks: Sequence[Chunk], mode: str, trailing: bytes = b""
) -> tuple[list[Event], P.Connection]:
    """The host's view of a transcript: its requests sent, the device's replies parsed."""
    events, _, host = replay(chunks, mode, trailing)
    return events, host


def replay_device(chunks: Sequence[Chunk], mode: str, trailing: bytes = b"") -> list[Event]:
    """The device's view: the host's bytes parsed as requests (sign-on accepted when echoed)."""
    return replay(chunks, mode, trailing)[1]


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
    A transcript keeps no times: ``gap_s`` is the pause before each device
    chunk that follows another one, the pacing of a recorded stream (its
    packets written at once carry device timers the driver's timer check
    rightly refuses as ahead of their arrival).
    """

    def __init__(self, chunks: Sequence[Chunk], gap_s: float = 0.0) -> None:
        self.chunks = list(chunks)
        self.gap_s = gap_s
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
                if self.gap_s and i > 0 and self.chunks[i - 1].direction == DEVICE:
                    time.sleep(self.gap_s)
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


def signed_on_host() -> P.Connection:
    """A host connection in session state, as after a successful sign-on."""
    host = P.Connection(P.HOST)
    host.send(P.SignOnAttempt())
    host.receive_data(P.SIGNON)
    assert isinstance(host.next_event(), SignOnEcho)
    host.send(P.Begin())
    host.receive_data(b"MSCR\0")
    host.next_event()
    assert host.state is P.State.SESSION
    return host


def answer_as_device(device: P.Connection, ev: Event) -> None:
    """What the device must send for the state to move on after ``ev``."""
    if isinstance(ev, P.SignOnAttempt):
        device.send(P.SignOnEcho())
    elif isinstance(ev, P.Begin):
        device.send(P.ProductId("MSCR"))
    elif isinstance(ev, P.EndSession) and device.state is P.State.ENDING:
        device.send(P.Echo(P.END_SESSION))
    elif isinstance(ev, P.PasswordSubmitted):
        device.send(P.PasswordReply(ev.command, True))
