"""Helpers for the daemon tests: free loopback ports, Zenoh sessions that never scout,
``idcmmd`` child processes. (A plain module, not a conftest, so that its name is unique.)"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import zenoh


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def test_config(
    listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer"
) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    # retry a connection every 0.1-0.5 s (default 1-4 s), for viewers opened before a daemon
    conf.insert_json5(
        "connect/retry",
        '{"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}',
    )
    return conf


test_config.__test__ = False  # type: ignore[attr-defined]


@contextlib.contextmanager
def session(
    listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer"
) -> Iterator[zenoh.Session]:
    s = zenoh.open(test_config(listen, connect, mode))
    try:
        yield s
    finally:
        s.close()


def wait_for(predicate, timeout: float = 10.0, step: float = 0.02, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def wait_port(port: int, timeout: float = 10.0) -> None:
    def up() -> bool:
        with socket.socket() as s:
            return s.connect_ex(("127.0.0.1", port)) == 0

    wait_for(up, timeout, what=f"127.0.0.1:{port} to listen")


class Child:
    """An ``idcmmd`` child process whose stdout and stderr are collected by threads."""

    def __init__(self, args: Sequence[str], env: dict[str, str] | None = None) -> None:
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        full_env.pop("NOTIFY_SOCKET", None)
        full_env.update(env or {})
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "idcmm.daemon", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=full_env,
        )
        self.out: list[str] = []
        self.err: list[str] = []
        self._threads = [
            threading.Thread(target=self._drain, args=(self.proc.stdout, self.out), daemon=True),
            threading.Thread(target=self._drain, args=(self.proc.stderr, self.err), daemon=True),
        ]
        for t in self._threads:
            t.start()

    @staticmethod
    def _drain(stream, into: list[str]) -> None:
        for line in stream:
            into.append(line)

    @property
    def stderr(self) -> str:
        return "".join(self.err)

    @property
    def stdout(self) -> str:
        return "".join(self.out)

    def wait_stderr(self, text: str, timeout: float = 20.0) -> None:
        def seen() -> bool:
            if self.proc.poll() is not None and text not in self.stderr:
                raise AssertionError(
                    f"exited ({self.proc.returncode}) before {text!r}:\n{self.stderr}"
                )
            return text in self.stderr

        wait_for(seen, timeout, what=f"{text!r} on stderr")

    def wait(self, timeout: float = 30.0) -> int:
        rc = self.proc.wait(timeout)
        for t in self._threads:
            t.join(5)
        return rc

    def stop(self, timeout: float = 5.0) -> int:
        """SIGTERM and wait; fails if it takes longer than ``timeout``."""
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            return self.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.wait()
            raise AssertionError(f"no exit within {timeout} s of SIGTERM:\n{self.stderr}") from None


def idcmmd(*args: str, env: dict[str, str] | None = None) -> Child:
    """Start ``idcmmd ARGS`` in a child process (the installed package, this interpreter)."""
    return Child(args, env)


def copy_calibration(folder: Path, preset: str = "paper-true") -> Path:
    """A writable copy of a shipped calibration (the paper's calibrated one by default)."""
    from idcmm.calibration.presets import preset_path

    path = folder / "calibration.json"
    path.write_bytes(preset_path(preset).read_bytes())
    return path


class FakeDaemon:
    """The daemon's Zenoh side: answers status, publishes what the test says."""

    def __init__(self, arm: str, digest: str) -> None:
        self.port = free_port()
        self._cm = session(listen=[endpoint(self.port)])
        self.s = self._cm.__enter__()
        status = json.dumps({"state": "connected", "calibration": {"digest": digest}})
        self._q = self.s.declare_queryable(
            f"idcmm/{arm}/status", lambda q: q.reply(q.key_expr, status)
        )
        self.point = self.s.declare_publisher(f"idcmm/{arm}/point")
        self.tip = self.s.declare_publisher(f"idcmm/{arm}/tip")
        self.status = self.s.declare_publisher(f"idcmm/{arm}/status")

    def wait_subscriber(self, pub) -> None:
        wait_for(lambda: pub.matching_status.matching, 15, what="the viewer's subscriber")

    def close(self) -> None:
        self._q.undeclare()
        self._cm.__exit__(None, None, None)


@contextlib.contextmanager
def notify_listener(path: Path, timeout: float = 2.0) -> Iterator[socket.socket]:
    """A Unix datagram socket bound at ``path``, standing in for systemd's NOTIFY_SOCKET."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(timeout)
    try:
        yield sock
    finally:
        sock.close()
