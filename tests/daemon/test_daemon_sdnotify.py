"""sd_notify against a real Unix datagram socket the test opens (path and abstract)."""

from __future__ import annotations

import os
import socket
import threading
from pathlib import Path

import pytest
from daemon_helpers import notify_listener

from idcmm.daemon.sdnotify import Notifier


@pytest.fixture
def listener(tmp_path: Path):
    with notify_listener(tmp_path / "notify") as sock:
        yield sock, str(tmp_path / "notify")


def test_ready_watchdog_status_on_a_path_socket(listener):
    sock, path = listener
    n = Notifier({"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready("publishing")
    assert sock.recv(4096) == b"READY=1\nSTATUS=publishing"
    assert n.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"
    assert n.stopping()
    assert sock.recv(4096) == b"STOPPING=1"
    n.close()
    assert not n.notify("READY=1")


def test_abstract_socket():
    name = f"idcmm-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.ready()
        assert sock.recv(4096) == b"READY=1"
    finally:
        sock.close()


def test_no_manager_is_a_no_op():
    n = Notifier({})
    assert not n.enabled and not n.ready() and n.watchdog_interval is None


def test_watchdog_interval_is_half_of_watchdog_usec():
    assert Notifier({"WATCHDOG_USEC": "10000000"}).watchdog_interval == 5.0
    other = Notifier({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": str(os.getpid() + 1)})
    assert other.watchdog_interval is None  # meant for another process


def test_unusable_socket_is_survived(tmp_path: Path):
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens")})
    assert not n.enabled and not n.ready()


def test_a_manager_that_stops_reading_never_blocks(listener):
    sock, path = listener
    n = Notifier({"NOTIFY_SOCKET": path})
    results: list[bool] = []
    # far beyond the receive queue; on a thread, so a blocking send fails the test
    worker = threading.Thread(target=lambda: results.extend(n.watchdog() for _ in range(500)))
    worker.start()
    worker.join(5.0)
    assert not worker.is_alive(), "sd_notify blocked on a full queue"
    assert results[0] and not all(results)  # the first ones queued, the rest dropped
    assert sock.recv(4096) == b"WATCHDOG=1"
