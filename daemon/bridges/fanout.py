"""A TCP server that sends every message to every client, and never waits for one.

Why not pyigtl's own ``OpenIGTLinkServer``: it is a ``socketserver.TCPServer``
that serves one connection at a time from one shared outgoing queue (each
message goes to whichever client's handler pops it) with blocking ``sendall``,
so a second Slicer would wait for the first to hang up, and a client that stops
reading stalls the sender. This server uses pyigtl only for the bytes of each
message.

One thread runs a ``selectors`` loop over non-blocking sockets. Each client
has its own pending messages; a message sent with a *key* replaces the pending
(not yet started) message of the same key, so a slow client gets the newest
transform instead of a growing backlog, while keyless messages (pedal strings)
queue in order. A client that holds more than ``max_backlog_bytes`` and has
taken nothing for ``stall_s`` is disconnected with a warning (a burst to a client
that keeps reading is not a stall); a client that hangs up or resets is dropped.
Bytes clients send are read and discarded (Slicer may send its own messages).
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import selectors
import socket
import threading
import time
from collections.abc import Callable, Hashable

log = logging.getLogger(__name__)

DEFAULT_MAX_BACKLOG = 4 * 1024 * 1024
DEFAULT_STALL_S = 5.0
_READ_CHUNK = 65536


class _Client:
    __slots__ = ("backlog", "current", "name", "pending", "progress_t", "sock")

    def __init__(self, sock: socket.socket, name: str) -> None:
        self.sock = sock
        self.name = name
        self.current = memoryview(b"")
        self.pending: dict[Hashable, bytes] = {}
        self.backlog = 0
        #: when the client last took bytes (or last had nothing to take)
        self.progress_t = time.monotonic()

    def add(self, key: Hashable, data: bytes) -> None:
        if not self.pending and not self.current:
            self.progress_t = time.monotonic()
        old = self.pending.pop(key, None)
        if old is not None:
            self.backlog -= len(old)
        self.pending[key] = data
        self.backlog += len(data)


class FanOutServer:
    """Listen on ``host:port`` (port 0: a free one) and fan messages out to every client.

    ``greeting()`` is called for each new client and returns the messages it gets
    first (the current status, the point list), as ``(key, bytes)`` pairs.
    """

    def __init__(
        self,
        host: str,
        port: int,
        *,
        greeting: Callable[[], list[tuple[Hashable | None, bytes]]] | None = None,
        max_backlog_bytes: int = DEFAULT_MAX_BACKLOG,
        stall_s: float = DEFAULT_STALL_S,
        send_buffer_bytes: int | None = None,
    ) -> None:
        #: called for each new client (settable after construction, e.g. by the bridge)
        self.greeting = greeting
        self._max_backlog = max_backlog_bytes
        self._stall_s = stall_s
        self._sndbuf = send_buffer_bytes
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._listener = socket.socket(family, socket.SOCK_STREAM)
        try:
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind((host, port))
            self._listener.listen(16)
        except OSError:
            self._listener.close()
            raise
        self._listener.setblocking(False)
        self.address: tuple[str, int] = self._listener.getsockname()[:2]
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sel = selectors.DefaultSelector()
        self._lock = threading.Lock()
        self._clients: dict[int, _Client] = {}
        self._unkeyed = itertools.count()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.exception: BaseException | None = None
        #: totals, for the bridge's log and the benchmark
        self.accepted = 0
        self.dropped_slow = 0

    # ---------------------------------------------------------------- any thread
    def start(self) -> None:
        self._sel.register(self._listener, selectors.EVENT_READ, "accept")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread = threading.Thread(target=self._run, name="igtl-server", daemon=True)
        self._thread.start()

    @property
    def client_count(self) -> int:
        with self._lock:
            return len(self._clients)

    def send(self, data: bytes, key: Hashable | None = None) -> None:
        """Queue ``data`` for every client (replacing a pending message of the same ``key``)."""
        with self._lock:
            if not self._clients:
                return
            k = key if key is not None else ("_", next(self._unkeyed))
            for client in self._clients.values():
                client.add(k, data)
        self._wake()

    def close(self, timeout: float = 2.0) -> None:
        """Stop the loop and close every socket; idempotent."""
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        with self._lock:
            for client in self._clients.values():
                client.sock.close()
            self._clients.clear()
        for s in (self._listener, self._wake_r, self._wake_w):
            s.close()
        self._sel.close()

    def _wake(self) -> None:
        # BlockingIOError: a wake-up is already pending; OSError: closing
        with contextlib.suppress(BlockingIOError, OSError):
            self._wake_w.send(b"\0")

    # -------------------------------------------------------------- loop thread
    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._update_interest()
                for sel_key, events in self._sel.select(timeout=1.0):
                    what = sel_key.data
                    if what == "accept":
                        self._accept()
                    elif what == "wake":
                        self._drain_wake()
                    else:
                        client: _Client = what
                        if events & selectors.EVENT_READ:
                            self._read(client)
                        if events & selectors.EVENT_WRITE and client.sock.fileno() >= 0:
                            self._write(client)
        except BaseException as exc:  # kept for the bridge to report, never lost
            self.exception = exc
            log.exception("OpenIGTLink server loop failed")

    def _update_interest(self) -> None:
        now = time.monotonic()
        with self._lock:
            clients = list(self._clients.values())
        for c in clients:
            if c.backlog > self._max_backlog and now - c.progress_t > self._stall_s:
                log.warning(
                    "OpenIGTLink client %s took nothing for %.1f s (%d bytes waiting): "
                    "disconnected",
                    c.name,
                    now - c.progress_t,
                    c.backlog,
                )
                self.dropped_slow += 1
                self._drop(c, "dropped")
                continue
            want = selectors.EVENT_READ
            if c.current or c.pending:
                want |= selectors.EVENT_WRITE
            try:
                if self._sel.get_key(c.sock).events != want:
                    self._sel.modify(c.sock, want, c)
            except (KeyError, ValueError):
                pass

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except BlockingIOError:
            pass

    def _accept(self) -> None:
        try:
            sock, addr = self._listener.accept()
        except BlockingIOError:
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self._sndbuf:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self._sndbuf)
        client = _Client(sock, f"{addr[0]}:{addr[1]}")
        for key, data in self.greeting() if self.greeting else ():
            client.add(key if key is not None else ("_", next(self._unkeyed)), data)
        with self._lock:
            self._clients[sock.fileno()] = client
        self._sel.register(sock, selectors.EVENT_READ, client)
        self.accepted += 1
        log.info("OpenIGTLink client %s connected (%d now)", client.name, self.client_count)

    def _drop(self, client: _Client, why: str) -> None:
        with self._lock:
            self._clients.pop(client.sock.fileno(), None)
        with contextlib.suppress(KeyError, ValueError):
            self._sel.unregister(client.sock)
        client.sock.close()
        log.info("OpenIGTLink client %s %s (%d left)", client.name, why, self.client_count)

    def _read(self, client: _Client) -> None:
        try:
            data = client.sock.recv(_READ_CHUNK)
        except BlockingIOError:
            return
        except OSError as exc:
            self._drop(client, f"lost: {exc.strerror or exc}")
            return
        if not data:
            self._drop(client, "disconnected")

    def _write(self, client: _Client) -> None:
        while True:
            if not client.current:
                with self._lock:
                    if not client.pending:
                        return
                    k = next(iter(client.pending))
                    data = client.pending.pop(k)
                    client.backlog -= len(data)
                client.current = memoryview(data)
            try:
                n = client.sock.send(client.current)
            except BlockingIOError:
                return
            except OSError as exc:
                self._drop(client, f"lost: {exc.strerror or exc}")
                return
            client.current = client.current[n:]
            client.progress_t = time.monotonic()
