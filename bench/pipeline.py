"""The stream path, before and after, beside Zenoh alone: emulator → pty → daemon → subscriber.

Phases, one after another in one run on one machine, each with its own
processes on 127.0.0.1 (an emulator per arm, journalling the moment each
packet's last byte is written; the daemon exactly as deployed, ``python -m
idcmm.daemon run --port <pty>``; this process's Zenoh subscriber, which
stamps each tip on arrival):

* ``bare``: a Zenoh publisher alone (this script's ``--bare`` mode), declared
  as the daemon declares its tip publisher, putting pre-built tip messages of
  the same form at the line's packet rate: the floor of publishing at all;
* ``echo``: the floor between the pty and Zenoh (``--echo``): ``poll``,
  ``os.read`` and one ``put`` per packet of a message pre-built to a tip's
  length, carrying only the packet's timer and counts (so it is matched like
  a tip) and the read's stamp: pty + wake-up + Zenoh + the Python subscriber;
* ``minimal``: the least a daemon can do (this script's ``--minimal`` mode):
  the driver signs on and starts the stream, then a loop of ``select``,
  ``os.read``, slicing, ``tip_and_stylus_one``, one ``%`` format and one
  ``put`` per packet, no checks: what the daemon is measured against;
* ``before``: the daemon of git revision ``--before`` (default 8939da3, where
  this work started), extracted with ``git archive`` into a temporary package
  tree and run from there;
* ``after``: the daemon of this working tree;
* ``after_u``: the same daemon with ``--tip-uncertainty`` ``--u-hz`` (2, the default) and a
  calibration with a covariance (Table 2 and one over its 26 free
  parameters): every tip carries ``u_mm``, recomputed that often.
  ``u_cost``: its CPU with a subscriber over ``after``'s, less one;
* ``arms``: ``--arms`` emulated arms (default 8), one ``after`` daemon per arm,
  each at line rate, one subscriber session for them all.

Each single-arm phase first measures its process CPU with no subscriber, then
declares one and measures again, with delivery and latency. Figures:

* CPU: the sum over the process's threads of ``/proc/<pid>/task/<tid>/schedstat``
  field 1 (ns on CPU, kept by the scheduler, exact) over the window / wall
  time, as a fraction of one core; per thread too, grouped by name (``main``:
  Python's thread; Zenoh's ``tx``, ``rx``, ``net``, ``acc``, ``app`` pools).
  Beside it, ``*_ticks``: utime + stime from ``/proc/<pid>/stat``, in 10 ms
  ticks, the method of the figures measured before; ``*_minus_ticks`` the
  difference, ``*_threads_gone`` threads that ended in the window (each
  window samples every thread once a second: a thread's time after its
  last sighting is missing from the schedstat sum, not from the ticks).
  ``ratio_to_bare``: with a subscriber, over the bare publisher's;
* delivered: tips received / packets the emulator wrote in the window, each
  tip matched to its packet by (device timer, counts);
* latency: subscriber callback − the emulator's write of the packet's last
  byte (p50, p99, max); ``time.monotonic`` is the system-wide
  CLOCK_MONOTONIC on Linux, so stamps compare across processes;
* its hops, split at each tip's ``t_ns`` (the publisher's wall-clock stamp
  of the read that completed the packet, brought back to monotonic with
  ``time.time() - time.monotonic()`` measured at each end of the window;
  ``clock_offset_drift_us`` is their difference): *line* (the write → the
  read stamp: the pty and the publisher's wake-up) and *daemon + Zenoh* (the
  stamp → the subscriber's callback). ``line_ms_min`` < 0 would say the
  clocks disagree.

The machine may be shared: compare the phases of one run (ratios), not
figures of different runs. The single-arm phases run ``--rounds`` times,
interleaved; each CPU figure is the least of its rounds (the round least
disturbed, as ``best_of`` in the other benches; its per-thread split and tick
figure come from that round; every round is in the JSON), delivery and
latency are over all rounds' tips. Prints JSON, then a readable table.

    python bench/pipeline.py [--seconds 10] [--rounds 3] [--before 8939da3] [--arms 8] [--u-hz 2]
        [--phases bare,echo,minimal,before,after,after_u,arms]
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import io
import json
import multiprocessing as mp
import os
import re
import select
import signal
import socket
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from _common import figure_table

REPO = Path(__file__).resolve().parent.parent
BEFORE = "8939da3"
PACKET_BYTES = 16  # 0x23: header, buttons, timer, six encoder fields
CALIBRATION = "preset:paper-true"
#: How often the ``after_u`` daemon recomputes a tip's uncertainty (Hz).
U_HZ = 2.0
#: The issue's targets (with one subscriber unless said otherwise).
TARGET_RATIO = 1.4
TARGET_NOSUB_CPU = 0.06
TARGET_P50_MS = 0.2
TARGET_P99_MS = 0.5
#: How far the bench's and a publisher's reading of ``time.time() - time.monotonic()``
#: may disagree when a tip's read stamp is compared with the packets' writes.
CLOCK_SLACK_S = 50e-6
#: How often a window samples each process's threads: a thread that ends within it loses
#: only its time since the last sample (≈ 0.3 ms of the bench's CPU a sample).
CPU_SAMPLE_S = 1.0


# ------------------------------------------------------------------ processes
def _emulator(link: str, baud: int, seed: int, conn: Any) -> None:
    """Child process: serve the paper arm until told to stop, then send the journal back."""
    from idcmm.daemon.emulated import build_emulator

    journal: list[tuple[float, int, tuple[int, ...]]] = []
    emu = build_emulator("paper", seed=seed, baudrate=baud)
    emu.journal = lambda r: journal.append((r.t_written, r.data[2] << 7 | r.data[3], r.counts))
    emu.serve_pty(link=link)
    conn.send("ready")
    conn.recv()
    emu.stop()
    conn.send(journal)


class Feed:
    """An emulator in its own process, on a pty behind ``link``."""

    def __init__(self, link: str, baud: int, seed: int) -> None:
        self.link = link
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_emulator, args=(link, baud, seed, child), daemon=True)
        self._proc.start()
        self.pid: int = self._proc.pid  # type: ignore[assignment]
        if not (self._conn.poll(30) and self._conn.recv() == "ready"):
            raise SystemExit("the emulator did not start")

    def stop(self) -> list[tuple[float, int, tuple[int, ...]]]:
        self._conn.send("stop")
        journal = self._conn.recv() if self._conn.poll(60) else []
        self._proc.join(10)
        return journal


class _Term:
    """SIGTERM as a flag the loops look at between packets (never stopping mid-``put``)."""

    def __init__(self) -> None:
        self.stop = False
        signal.signal(signal.SIGTERM, self._on_term)

    def _on_term(self, *_: object) -> None:
        self.stop = True


@contextlib.contextmanager
def _publishing(endpoint: str, name: str, arm: Any = None) -> Iterator[Any]:
    """A tip publisher on a session listening on ``endpoint``, configured as the daemon's;
    undeclared, and ``arm`` closed, when the loop ends."""
    import zenoh

    from idcmm.daemon.config import ZenohSettings, zenoh_config_from

    with zenoh.open(zenoh_config_from(ZenohSettings(listen=[endpoint]))) as session:
        pub = _tip_publisher(session, name)
        try:
            yield pub
        finally:
            pub.undeclare()
    if arm is not None:
        arm.close()


def _take_over(port: str, baud: int) -> tuple[Any, int]:
    """The driver signs on and starts the stream; the caller then reads the port's fd itself."""
    from idcmm.driver.arm import Arm
    from idcmm.driver.stream import StreamSettings

    arm = Arm(port, baudrate=baud)
    arm.open()
    arm.start_stream(StreamSettings())
    return arm, arm._transport._fd  # type: ignore[union-attr]  # a bench's liberty


def _packets(buf: bytes) -> tuple[list[bytes], bytes]:
    """The whole 16-byte packets at the front of ``buf``, and what is left after them.

    Out of step, bytes are skipped to the next header (0xA3: the only byte
    with its top bit set in a packet).
    """
    out = []
    while len(buf) >= PACKET_BYTES:
        if buf[0] != 0xA3:
            buf = buf[1:]
            continue
        out.append(buf[:PACKET_BYTES])
        buf = buf[PACKET_BYTES:]
    return out, buf


def _bare_publisher(endpoint: str, rate_hz: float) -> int:
    """``--bare``: put pre-built tips at ``rate_hz`` until SIGTERM, as the daemon declares them."""
    from idcmm.calibration.presets import load_preset
    from idcmm.daemon.messages import TipEncoder

    model = load_preset("paper-true")
    encoder = TipEncoder(model.digest())
    messages = []
    for i in range(int(rate_hz)):  # one second of distinct tips, formatted before the clock runs
        joints = (10.0 + i * 0.01, 20.0, 30.0, 40.0, 50.0)
        tip, axis = model.tip_and_stylus_one(joints)
        messages.append(encoder.encode(i, time.time_ns(), i, tip, axis, joints, 0))
    term = _Term()
    with _publishing(endpoint, "bare") as pub:
        _notify("READY=1")
        period, n = 1.0 / rate_hz, len(messages)
        put, sleep, mono = pub.put, time.sleep, time.monotonic
        t, i = mono(), 0
        while not term.stop:
            t += period
            delay = t - mono()
            if delay > 0:
                sleep(delay)
            put(messages[i % n])
            i += 1
    return 0


def _minimal_loop(endpoint: str, port: str, baud: int) -> int:
    """``--minimal``: the least a daemon can do per packet, to compare the real one against.

    Signs on and starts the stream with the driver, then takes over its port:
    ``select``, ``os.read``, slicing 16-byte packets, ``tip_and_stylus_one``,
    one ``%`` format and one ``put`` per packet; no checks, no events, no status.
    """
    from idcmm.calibration.presets import load_preset
    from idcmm.daemon.messages import TipEncoder

    model = load_preset("paper-true")
    fmt = TipEncoder(model.digest())._fmt  # the daemon's own format string
    term = _Term()
    arm, fd = _take_over(port, baud)
    cpr = arm.info.counts_per_rev
    scale = [360.0 / c for c in cpr[:5]]
    mask = [c - 1 for c in cpr[:5]]
    with _publishing(endpoint, "minimal", arm) as pub:
        put, tip_one, offset = pub.put, model.tip_and_stylus_one, time.time() - time.monotonic()
        buf, seq, ready = b"", 0, False
        while not term.stop:
            if not select.select([fd], [], [], 0.2)[0]:
                continue
            packets, buf = _packets(buf + os.read(fd, 4096))
            t = time.monotonic()
            for b in packets:
                seq += 1
                joints = tuple(
                    ((b[4 + 2 * i] << 7 | b[5 + 2 * i]) & mask[i]) * scale[i] for i in range(5)
                )
                tip, axis = tip_one(joints)
                timer = b[2] << 7 | b[3]
                ns = int((t + offset) * 1e9)
                put((fmt % (seq, ns, timer, *tip, *axis, *joints, b[1])).encode())
            if not ready:
                ready = True
                _notify("READY=1")
    return 0


def _echo_loop(endpoint: str, port: str, baud: int) -> int:
    """``--echo``: the floor between the pty and Zenoh, for the others' latency and CPU.

    Signs on and starts the stream with the driver, then takes over its port:
    ``poll``, ``os.read``, and per complete packet one ``put`` of a message
    pre-built to a tip's length, into which go only what the subscriber
    matches by (the packet's timer and five counts, as sent) and the read's
    stamp: no kinematics, no decoding beyond that, no checks.
    """
    from idcmm.calibration.presets import load_preset
    from idcmm.daemon.messages import TipEncoder

    model = load_preset("paper-true")
    joints = (10.0, 20.0, 30.0, 40.0, 50.0)
    sample = TipEncoder(model.digest()).encode(
        1, time.time_ns(), 1, *model.tip_and_stylus_one(joints), joints, 0
    )
    head = b'{"seq":%d,"t_ns":%d,"t_device":%d,"counts":[%d,%d,%d,%d,%d],"pad":"'
    pad = len(sample) - len(head % (1, time.time_ns(), 1, 0, 0, 0, 0, 0)) - 2
    template = head + b"." * max(0, pad) + b'"}'
    term = _Term()
    arm, fd = _take_over(port, baud)
    poller = select.poll()
    poller.register(fd, select.POLLIN)
    with _publishing(endpoint, "echo", arm) as pub:
        put, poll, read, mono = pub.put, poller.poll, os.read, time.monotonic
        offset = time.time() - mono()
        buf, seq, ready = b"", 0, False
        while not term.stop:
            if not poll(200):
                continue
            packets, buf = _packets(buf + read(fd, 4096))
            ns = int((mono() + offset) * 1e9)
            for b in packets:
                seq += 1
                timer = b[2] << 7 | b[3]
                c0, c1, c2 = b[4] << 7 | b[5], b[6] << 7 | b[7], b[8] << 7 | b[9]
                c3, c4 = b[10] << 7 | b[11], b[12] << 7 | b[13]
                put(template % (seq, ns, timer, c0, c1, c2, c3, c4))
            if not ready:
                ready = True
                _notify("READY=1")
    return 0


def _tip_publisher(session: Any, arm: str) -> Any:
    """A tip publisher declared as :class:`idcmm.daemon.service.publish.Channels` declares it."""
    import zenoh

    from idcmm.daemon.messages import Leaf, key

    return session.declare_publisher(
        key(arm, Leaf.TIP),
        encoding=zenoh.Encoding.APPLICATION_JSON,
        congestion_control=zenoh.CongestionControl.DROP,
    )


def _notify(text: str) -> None:
    path = os.environ.get("NOTIFY_SOCKET")
    if path:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.sendto(text.encode(), path)


# ------------------------------------------------------------------------ CPU
def _cpu_seconds(pid: int) -> float:
    """The process's utime + stime (all threads, living and gone), in 1/CLK_TCK steps."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def parse_schedstat(text: str) -> int:
    """Nanoseconds on CPU: field 1 of ``/proc/<pid>/task/<tid>/schedstat``.

    The scheduler's own running sum, exact to the nanosecond, where utime and
    stime come in 10 ms ticks (and the split between them is tick-sampled).
    """
    return int(text.split()[0])


def thread_group(pid: int, tid: int, comm: str) -> str:
    """What a thread is counted under: ``main`` for the process's first thread (Python's),
    else its name without the pool index (Zenoh's ``rx-3`` → ``rx``)."""
    if tid == pid:
        return "main"
    return re.sub(r"-\d+$", "", comm) or comm


@dataclass(frozen=True)
class CpuSample:
    """One process's CPU at one moment, both ways."""

    pid: int
    ticks_s: float  # utime + stime
    threads: dict[int, tuple[str, int]]  # tid -> (name, ns on CPU)


def sample_cpu(pid: int) -> CpuSample:
    """Every thread's schedstat (a thread gone between listing and reading is left out)."""
    threads: dict[int, tuple[str, int]] = {}
    task = Path(f"/proc/{pid}/task")
    for entry in os.listdir(task):
        tid = int(entry)
        try:
            comm = (task / entry / "comm").read_text().strip()
            ns = parse_schedstat((task / entry / "schedstat").read_text())
        except (FileNotFoundError, ProcessLookupError):
            continue
        threads[tid] = (thread_group(pid, tid, comm), ns)
    return CpuSample(pid, _cpu_seconds(pid), threads)


@dataclass(frozen=True)
class CpuUse:
    """CPU of one process (or several summed) over a window, as fractions of one core."""

    cpu: float  # schedstat, all threads: the headline
    ticks: float  # utime + stime, for comparison with the figures measured that way
    threads: dict[str, float]  # by thread_group
    threads_new: int  # born within the window: counted whole (they start at 0)
    threads_gone: int  # ended within the window: their time in it is missing from ``cpu``

    def __add__(self, other: CpuUse) -> CpuUse:
        threads = dict(self.threads)
        for name, x in other.threads.items():
            threads[name] = threads.get(name, 0.0) + x
        return CpuUse(
            self.cpu + other.cpu,
            self.ticks + other.ticks,
            threads,
            self.threads_new + other.threads_new,
            self.threads_gone + other.threads_gone,
        )

    def figures(self, prefix: str) -> dict[str, Any]:
        """The JSON figures, ``prefix`` naming the window (``cpu_one_subscriber``)."""
        return {
            prefix: self.cpu,
            f"{prefix}_ticks": self.ticks,
            f"{prefix}_minus_ticks": self.cpu - self.ticks,
            f"{prefix}_threads": {k: round(v, 5) for k, v in sorted(self.threads.items())},
            f"{prefix}_threads_new": self.threads_new,
            f"{prefix}_threads_gone": self.threads_gone,
        }


NO_CPU = CpuUse(0.0, 0.0, {}, 0, 0)


def cpu_use(samples: Sequence[CpuSample], wall_s: float) -> CpuUse:
    """The CPU one process used from its first sample to its last, ``wall_s`` apart.

    Each thread's time is its last sighting's sum less its first one's; a
    thread first seen after the first sample was born in the window and
    counts whole. A thread missing from the last sample ended in the window
    and its time after its last sighting is lost (the tick figure keeps it:
    ``figures`` reports the difference), hence samples through the window.
    A tid whose name changed or whose sum went back is a new thread on a
    reused tid.
    """
    first: dict[tuple[int, str], int] = {}  # each thread's sum when first seen
    last: dict[tuple[int, str], int] = {}
    ended: dict[str, int] = {}  # lives that ended on a tid used again
    new = gone = 0
    for k, sample in enumerate(samples):
        for tid, (name, ns) in sample.threads.items():
            life = (tid, name)
            seen = last.get(life)
            if seen is not None and ns < seen:  # the tid reused under the same name
                ended[name] = ended.get(name, 0) + seen - first[life]
                gone += 1
                seen = None
            if seen is None:
                first[life] = ns if k == 0 else 0
                new += k > 0
            last[life] = ns
    final = {(tid, name) for tid, (name, _) in samples[-1].threads.items()}
    gone += sum(life not in final for life in last)
    by_name = dict(ended)
    for life, ns in last.items():
        by_name[life[1]] = by_name.get(life[1], 0) + ns - first[life]
    threads = {k: v * 1e-9 / wall_s for k, v in by_name.items()}
    ticks = (samples[-1].ticks_s - samples[0].ticks_s) / wall_s
    return CpuUse(sum(threads.values()), ticks, threads, new, gone)


def wall_offset() -> float:
    """``time.time() - time.monotonic()`` as the daemon's clock takes it, to ~1 µs.

    The read of ``time.time`` bracketed by two of ``time.monotonic``; the
    narrowest of a few brackets, its middle.
    """
    best = (float("inf"), 0.0)
    for _ in range(5):
        m0 = time.monotonic()
        w = time.time()
        m1 = time.monotonic()
        best = min(best, (m1 - m0, w - (m0 + m1) / 2))
    return best[1]


def read_time(t_ns: int, offset: float) -> float:
    """A publisher's wall-clock stamp ``t_ns`` as ``time.monotonic`` seconds, ``offset`` being
    wall − monotonic (in integer ns first: no 0.2 µs rounding of a 1.7e9 s float)."""
    return (t_ns - round(offset * 1e9)) * 1e-9


def split_hops(t_written: float, t_ns: int, t_recv: float, offset: float) -> tuple[float, float]:
    """A tip's latency in its two hops, in seconds: *line* (the emulator's write of the
    last byte → the publisher's read stamp ``t_ns``) and *daemon + Zenoh* (the stamp →
    the subscriber's callback). ``t_written`` and ``t_recv`` are ``time.monotonic``."""
    t_read = read_time(t_ns, offset)
    return t_read - t_written, t_recv - t_read


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _percentile(sorted_values: list[float], q: float) -> float:
    if not sorted_values:
        return float("nan")
    i = min(len(sorted_values) - 1, max(0, round(q / 100 * (len(sorted_values) - 1))))
    return sorted_values[i]


@contextlib.contextmanager
def package_tree(rev: str) -> Iterator[Path]:
    """Revision ``rev`` of this repository as an importable ``idcmm`` package tree.

    ``git archive`` (no worktree registered, nothing in the repository
    touched); the three layers linked under a regular ``idcmm`` package, which
    ``PYTHONPATH`` puts ahead of the editable install of the working tree.
    """
    with tempfile.TemporaryDirectory(prefix=f"idcmm-{rev}-") as tmp:
        root = Path(tmp)
        archive = subprocess.run(
            ["git", "-C", str(REPO), "archive", "--format=tar", rev],
            capture_output=True,
            check=True,
        ).stdout
        src = root / "src"
        src.mkdir()
        with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
            tar.extractall(src, filter="data")
        pkg = root / "pkg" / "idcmm"
        pkg.mkdir(parents=True)
        (pkg / "__init__.py").write_text("")
        for layer in ("driver", "calibration", "daemon"):
            (pkg / layer).symlink_to(src / layer, target_is_directory=True)
        yield root / "pkg"


@dataclass
class Daemon:
    """One publishing process (a daemon or the bare publisher) and what it is measured by."""

    name: str
    arm: str
    endpoint: str
    proc: subprocess.Popen
    log: Any
    feed: Feed | None = None
    received: list[tuple[float, bytes]] = field(default_factory=list)
    journal: list[tuple[float, int, tuple[int, ...]]] = field(default_factory=list)
    status: dict[str, Any] = field(default_factory=dict)  # the daemon's last status


def _start(
    name: str,
    arm: str,
    folder: Path,
    baud: int,
    seed: int,
    tree: Path | None,
    mode: str = "daemon",
    u_hz: float = U_HZ,
) -> Daemon:
    """An emulator and a publisher, ready when it returns: ``mode`` ``daemon`` (``idcmmd
    run``), ``daemon_u`` (with ``--tip-uncertainty u_hz``), ``bare`` (no emulator),
    ``minimal`` or ``echo`` (this script's loops)."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    notify_path = folder / f"notify-{arm}"
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(notify_path))
    notify.settimeout(60)
    env = {**os.environ, "NOTIFY_SOCKET": str(notify_path)}
    if tree is not None:
        env["PYTHONPATH"] = str(tree)
    log = (folder / f"{arm}.log").open("w+")  # a file, not a pipe nobody reads while it runs
    feed = None
    link = str(folder / f"{arm}.pty")
    if mode == "bare":
        rate = baud / 10 / PACKET_BYTES
        cmd = [sys.executable, __file__, "--bare", endpoint, "--rate", str(rate)]
    elif mode in ("minimal", "echo"):
        feed = Feed(link, baud, seed)
        cmd = [sys.executable, __file__, f"--{mode}", endpoint, "--port", link, "--baud", str(baud)]
    else:
        feed = Feed(link, baud, seed)
        cal = CALIBRATION
        extra: list[str] = []
        if mode == "daemon_u":
            cal, extra = str(covariance_calibration(folder)), ["--tip-uncertainty", str(u_hz)]
        cmd = [sys.executable, "-m", "idcmm.daemon", "run", "--port", link, "--baud", str(baud),
               "--calibration", cal, "--arm", arm, "--listen", endpoint,
               "--no-scouting", *extra]  # fmt: skip
    proc = subprocess.Popen(cmd, env=env, stderr=log, stdout=subprocess.DEVNULL, cwd=folder)
    d = Daemon(name, arm, endpoint, proc, log, feed)
    try:
        while b"READY=1" not in notify.recv(4096):
            pass
    except TimeoutError:
        _stop(d)
        raise SystemExit(f"{name}: no READY=1 within 60 s:\n{_log_text(d)}") from None
    finally:
        notify.close()
    return d


def covariance_calibration(folder: Path) -> Path:
    """Table 2 with a covariance over every parameter but the base frame's and D (a file)."""
    import numpy as np

    from idcmm.calibration.files import write_calibration
    from idcmm.calibration.model import PARAMETER_NAMES
    from idcmm.calibration.presets import load_preset
    from idcmm.calibration.solver.noise import THREEDX_COUNTS_PER_REV, NoiseModel
    from idcmm.calibration.uncertainty import CalibrationCovariance

    held = {"d1": "the base frame", "e1": "the base frame", "D": "the certificate"}
    free = tuple(n for n in PARAMETER_NAMES if n not in held)
    a = np.random.default_rng(0).normal(size=(len(free), len(free))) * 1e-3
    noise = NoiseModel.from_counts(THREEDX_COUNTS_PER_REV, repeatability_deg=(0.005,) * 5)
    cov = CalibrationCovariance(free, a @ a.T + 1e-8 * np.eye(len(free)), held, noise)
    path = folder / "covariance-calibration.json"
    write_calibration(load_preset("paper-true").replace(covariance=cov), path)
    return path


def _log_text(d: Daemon) -> str:
    d.log.seek(0)
    return d.log.read()


def _stop(d: Daemon) -> None:
    if d.proc.poll() is None:
        d.proc.send_signal(signal.SIGTERM)
        try:
            d.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            d.proc.kill()
            d.proc.wait()
    if d.feed is not None:
        d.journal = d.feed.stop()
    if d.proc.returncode not in (0, -signal.SIGTERM):
        raise SystemExit(f"{d.name} exited {d.proc.returncode}:\n{_log_text(d)}")


@dataclass
class Window:
    """A measuring window: its bounds, the wall clock's offset at each end, and CPU."""

    t0: float
    t1: float
    offset0: float  # wall − monotonic at t0
    offset1: float  # ... and at t1
    daemons: list[CpuUse]  # each publishing process
    emulators: CpuUse  # all the emulator processes together
    subscriber: CpuUse  # this process (the subscriber's callbacks)

    @property
    def offset(self) -> float:
        return (self.offset0 + self.offset1) / 2


def _cpu_window(daemons: list[Daemon], seconds: float) -> Window:
    """CPU of the daemons, their emulators and this process over ``seconds``."""
    pids = [d.proc.pid for d in daemons]
    feeds = [d.feed.pid for d in daemons if d.feed is not None]
    procs = [*pids, *feeds, os.getpid()]
    off0 = wall_offset()
    t0 = time.monotonic()
    samples: list[list[CpuSample]] = [[sample_cpu(p) for p in procs]]
    t1, end = t0, t0 + seconds
    while (left := end - t1) > 0:
        time.sleep(min(CPU_SAMPLE_S, left))
        t1 = time.monotonic()
        samples.append([sample_cpu(p) for p in procs])
    off1 = wall_offset()
    wall = t1 - t0
    uses = [cpu_use(column, wall) for column in zip(*samples, strict=True)]
    n = len(pids)
    return Window(t0, t1, off0, off1, uses[:n], sum(uses[n:-1], NO_CPU), uses[-1])


@contextlib.contextmanager
def _subscribed(daemons: list[Daemon]) -> Iterator[None]:
    """One Zenoh session connected to every daemon, one subscriber per arm's tips."""
    import zenoh

    from idcmm.daemon.config import ZenohSettings, zenoh_config_from

    conf = zenoh_config_from(ZenohSettings(listen=[], connect=[d.endpoint for d in daemons]))
    mono = time.monotonic
    with zenoh.open(conf) as session:
        subs = [
            session.declare_subscriber(
                f"idcmm/{d.arm}/tip",
                lambda s, into=d.received: into.append((mono(), s.payload.to_bytes())),
            )
            for d in daemons
        ]
        subs += [
            session.declare_subscriber(
                f"idcmm/{d.arm}/status",
                lambda s, d=d: setattr(d, "status", json.loads(s.payload.to_bytes())),
            )
            for d in daemons
        ]
        deadline = mono() + 10
        while not all(d.received for d in daemons) and mono() < deadline:
            time.sleep(0.01)
        time.sleep(1.0)  # warm-up
        try:
            yield
        finally:
            time.sleep(0.2)  # the last tips of the window
            for s in subs:
                s.undeclare()


def _last_untaken(times: list[float], before: float, key: tuple, taken: set) -> int:
    """The index of the last of ``times`` (sorted) not after ``before`` that no tip took, or -1."""
    i = bisect.bisect_right(times, before) - 1
    while i >= 0 and (key, i) in taken:
        i -= 1
    return i


def _match(d: Daemon, t_start: float, t_end: float, offset: float) -> dict[str, Any]:
    """Delivery and latency of the tips ``d`` published for packets written in the window.

    Each tip is matched to its packet by (device timer, counts): from its
    ``counts`` if it carries them (the echo loop), else from ``joint_deg``.
    Of the packets with that key, the last written before the tip's read
    stamp ``t_ns`` (within :data:`CLOCK_SLACK_S`) that no other tip took: an
    arm at rest whose emulator, starved, sends two packets within one timer
    tick gives two packets one key, 1.4 ms apart, and a tip late by more than
    that must still go to the first. Latency is split in its hops at the same
    stamp (see :func:`split_hops`), ``offset`` being the wall clock's offset
    over the window. A stamp earlier than every untaken packet of its key
    (a publisher's clock offset taken across a preemption) leaves the tip
    matched by arrival, so delivery never depends on the stamps.
    """
    from idcmm.driver.emulator import DEFAULT_COUNTS_PER_REV as CPR

    writes: dict[tuple, list[float]] = {}
    sent = 0
    for t_written, timer, counts in d.journal:
        writes.setdefault((timer, *counts[:5]), []).append(t_written)
        sent += t_start <= t_written < t_end
    total, line, onward = [], [], []
    taken: set[tuple[tuple, int]] = set()
    by_arrival = 0
    for t_recv, payload in d.received:
        msg = json.loads(payload)
        if "counts" in msg:
            counts = tuple(msg["counts"])
        else:
            joints = zip(msg["joint_deg"], CPR, strict=True)
            counts = tuple(round(q * c / 360.0) & 0x3FFF for q, c in joints)
        key = (msg["t_device"], *counts)
        times = writes.get(key)
        if not times:
            continue
        t_read = read_time(msg["t_ns"], offset)
        i = _last_untaken(times, min(t_recv, t_read + CLOCK_SLACK_S), key, taken)
        if i < 0:  # a stamp earlier than its packet: delivered all the same, matched by arrival
            i = _last_untaken(times, t_recv, key, taken)
            by_arrival += i >= 0
        if i >= 0 and t_start <= times[i] < t_end:
            taken.add((key, i))
            total.append((t_recv - times[i]) * 1e3)
            hops = split_hops(times[i], msg["t_ns"], t_recv, offset)
            line.append(hops[0] * 1e3)
            onward.append(hops[1] * 1e3)
    out: dict[str, Any] = {
        "packets_sent": sent,
        "_ms": total,
        "_line_ms": line,
        "_onward_ms": onward,
        "matched_by_arrival": by_arrival,  # read stamp before every packet of its key
    }
    out.update(latency_figures(sent, total, line, onward))
    # what the daemon itself refused or could not decode (since it started)
    out.update(
        daemon_decode_errors=d.status.get("decode_errors"),
        daemon_implausible_by=d.status.get("implausible_by"),
        daemon_reconnects=d.status.get("reconnects"),
    )
    return out


def latency_figures(
    sent: int, total: list[float], line: list[float], onward: list[float]
) -> dict[str, Any]:
    """Delivery, latency and its hops (ms), from each matched tip's figures in any order."""
    ms, line, onward = sorted(total), sorted(line), sorted(onward)
    return {
        "tips_delivered": len(ms),
        "delivered_fraction": len(ms) / sent if sent else 0.0,
        "latency_ms_p50": _percentile(ms, 50),
        "latency_ms_p99": _percentile(ms, 99),
        "latency_ms_max": ms[-1] if ms else float("nan"),
        "line_ms_p50": _percentile(line, 50),
        "line_ms_p99": _percentile(line, 99),
        "line_ms_min": line[0] if line else float("nan"),  # < 0: the clocks do not agree
        "daemon_zenoh_ms_p50": _percentile(onward, 50),
        "daemon_zenoh_ms_p99": _percentile(onward, 99),
    }


# --------------------------------------------------------------------- phases
def single(
    name: str, seconds: float, baud: int, tree: Path | None, u_hz: float = U_HZ
) -> dict[str, Any]:
    """One publisher: CPU with no subscriber, then CPU, delivery and latency with one."""
    mode = name if name in ("bare", "minimal", "echo") else "daemon"
    mode = "daemon_u" if name == "after_u" else mode
    with tempfile.TemporaryDirectory(prefix=f"idcmm-bench-{name}-") as tmp:
        d = _start(name, name, Path(tmp), baud, 1, tree, mode, u_hz)
        try:
            time.sleep(1.0)  # warm-up
            (nosub,) = _cpu_window([d], seconds).daemons
            with _subscribed([d]):
                w = _cpu_window([d], seconds)
        finally:
            _stop(d)
        t0, t1 = w.t0, w.t1
        out: dict[str, Any] = {
            "seconds": round(t1 - t0, 3),
            **nosub.figures("cpu_no_subscriber"),
            **w.daemons[0].figures("cpu_one_subscriber"),
            "cpu_emulator": w.emulators.cpu,
            "cpu_emulator_ticks": w.emulators.ticks,
            "cpu_subscriber": w.subscriber.cpu,
            "cpu_subscriber_ticks": w.subscriber.ticks,
            "clock_offset_drift_us": (w.offset1 - w.offset0) * 1e6,
        }
        if mode == "bare":
            rate = baud / 10 / PACKET_BYTES
            got = sum(t0 <= t < t1 for t, _ in d.received)
            out["sent_rate_hz"] = rate
            out["delivered_fraction"] = got / (rate * (t1 - t0))
        else:
            out.update(_match(d, t0, t1, w.offset))
            out["sent_rate_hz"] = out["packets_sent"] / (t1 - t0)
            out["tips_with_u"] = sum(b'"u_mm"' in payload for _, payload in d.received)
            out["tips_received"] = len(d.received)
        return out


def many(n: int, seconds: float, baud: int) -> dict[str, Any]:
    """``n`` arms, one daemon each, all at line rate, one subscriber session."""
    with tempfile.TemporaryDirectory(prefix="idcmm-bench-arms-") as tmp:
        daemons: list[Daemon] = []
        try:
            for i in range(n):
                daemons.append(_start(f"arm{i}", f"arm{i}", Path(tmp), baud, 1 + i, None))
            time.sleep(1.0)
            with _subscribed(daemons):
                w = _cpu_window(daemons, seconds)
        finally:
            for d in daemons:
                _stop(d)
        per_arm = [_match(d, w.t0, w.t1, w.offset) for d in daemons]
        for a in per_arm:
            for k in ("_ms", "_line_ms", "_onward_ms"):
                del a[k]
    total = sum(w.daemons, NO_CPU)
    return {
        "arms": n,
        "seconds": round(w.t1 - w.t0, 3),
        **total.figures("cpu_total"),
        "cpu_per_daemon": [u.cpu for u in w.daemons],
        "cpu_per_daemon_ticks": [u.ticks for u in w.daemons],
        "cpu_per_daemon_threads": [
            {k: round(v, 5) for k, v in sorted(u.threads.items())} for u in w.daemons
        ],
        "cpu_emulators": w.emulators.cpu,
        "cpu_emulators_ticks": w.emulators.ticks,
        "cpu_subscriber": w.subscriber.cpu,
        "cpu_subscriber_ticks": w.subscriber.ticks,
        "clock_offset_drift_us": (w.offset1 - w.offset0) * 1e6,
        "packets_sent": sum(a["packets_sent"] for a in per_arm),
        "tips_delivered": sum(a["tips_delivered"] for a in per_arm),
        "matched_by_arrival": sum(a["matched_by_arrival"] for a in per_arm),
        "delivered_fraction_min": min(a["delivered_fraction"] for a in per_arm),
        "latency_ms_p50_max": max(a["latency_ms_p50"] for a in per_arm),
        "latency_ms_p99_max": max(a["latency_ms_p99"] for a in per_arm),
        "latency_ms_max": max(a["latency_ms_max"] for a in per_arm),
        "line_ms_p99_max": max(a["line_ms_p99"] for a in per_arm),
        "daemon_zenoh_ms_p99_max": max(a["daemon_zenoh_ms_p99"] for a in per_arm),
        "per_arm": per_arm,
    }


#: In the order they run; ``echo``, the floor the others' latency is read against, is on by
#: default (≈ 2 windows a round): without it a run cannot say what the machine allows.
PHASES = ("bare", "echo", "minimal", "before", "after", "after_u", "arms")
SINGLE = PHASES[:-1]
PUBLISHERS = ("echo", "minimal", "before", "after", "after_u")  # compared with ``bare``


def _combine(rounds: list[dict[str, Any]]) -> dict[str, Any]:
    """Rounds of one phase as one figure: each window's CPU from its least round (the one
    least disturbed by the machine's other work, as ``best_of``; the per-thread split and
    tick figure of that same round), every tip's delivery and latency together."""
    out: dict[str, Any] = {}
    for window in ("cpu_no_subscriber", "cpu_one_subscriber"):
        best = min(rounds, key=lambda r: r[window])
        out.update({k: v for k, v in best.items() if k.startswith(window)})
        out[f"{window}_rounds"] = [round(r[window], 5) for r in rounds]
        out[f"{window}_ticks_rounds"] = [round(r[f"{window}_ticks"], 5) for r in rounds]
    out["clock_offset_drift_us_max"] = max(abs(r["clock_offset_drift_us"]) for r in rounds)
    if "packets_sent" in rounds[0]:
        lists = [[x for r in rounds for x in r.pop(k)] for k in ("_ms", "_line_ms", "_onward_ms")]
        sent = sum(r["packets_sent"] for r in rounds)
        out.update(packets_sent=sent, **latency_figures(sent, *lists))
        out["matched_by_arrival"] = sum(r["matched_by_arrival"] for r in rounds)
        for k in ("tips_with_u", "tips_received"):
            out[k] = sum(r.get(k, 0) for r in rounds)
    else:
        out["delivered_fraction"] = min(r["delivered_fraction"] for r in rounds)
    out["rounds"] = rounds
    return out


def run(
    seconds: float,
    baud: int,
    before: str | None,
    arms: int,
    phases: tuple[str, ...] = PHASES,
    rounds: int = 1,
    u_hz: float = U_HZ,
) -> dict[str, Any]:
    """The phases in order, the single-arm ones ``rounds`` times over, interleaved."""
    out: dict[str, Any] = {
        "u_hz": u_hz,
        "baud": baud,
        "window_s": seconds,
        "wire_time_ms": PACKET_BYTES * 10 / baud * 1e3,
        "cores": os.cpu_count(),
        "load_avg_start": [round(x, 2) for x in os.getloadavg()],
        "before_rev": before,
        "rounds": rounds,
        "cpu_method": "schedstat (ns on CPU, summed over threads); *_ticks: utime+stime",
    }
    runs: dict[str, list[dict[str, Any]]] = {}
    with contextlib.ExitStack() as stack:
        tree = stack.enter_context(package_tree(before)) if before and "before" in phases else None
        for _ in range(rounds):
            for phase in SINGLE:
                if phase not in phases or (phase == "before" and tree is None):
                    continue
                phase_tree = tree if phase == "before" else None
                runs.setdefault(phase, []).append(single(phase, seconds, baud, phase_tree, u_hz))
    for phase, results in runs.items():
        out[phase] = _combine(results)
    for phase in PUBLISHERS:
        if phase in out and "bare" in out:
            p, b = out[phase], out["bare"]
            p["ratio_to_bare"] = p["cpu_one_subscriber"] / b["cpu_one_subscriber"]
            p["ratio_to_bare_ticks"] = (
                p["cpu_one_subscriber_ticks"] / b["cpu_one_subscriber_ticks"]
                if b["cpu_one_subscriber_ticks"]
                else float("nan")
            )
    if "after" in out and "after_u" in out:
        out["u_cost"] = (
            out["after_u"]["cpu_one_subscriber"] / out["after"]["cpu_one_subscriber"] - 1
        )
        out["u_cost_no_subscriber"] = (
            out["after_u"]["cpu_no_subscriber"] / out["after"]["cpu_no_subscriber"] - 1
        )
    if arms and "arms" in phases:
        out["arms"] = many(arms, seconds, baud)
    out["load_avg_end"] = [round(x, 2) for x in os.getloadavg()]
    a = out.get("after", {})
    out["targets_met"] = bool(
        a
        and a.get("ratio_to_bare", float("inf")) <= TARGET_RATIO
        and a["cpu_no_subscriber"] <= TARGET_NOSUB_CPU
        and a["latency_ms_p50"] <= TARGET_P50_MS
        and a["latency_ms_p99"] <= TARGET_P99_MS
        and a["delivered_fraction"] >= 1.0
        and ("arms" not in out or out["arms"]["delivered_fraction_min"] >= 1.0)
    )
    return out


def _pct(x: float, digits: int = 1) -> str:
    return f"{100 * x:.{digits}f} %"


def _by_thread(threads: dict[str, float]) -> str:
    """``main 5.1 · tx 2.9 · rx 0.3 %``: largest first, those under 0.05 % as ``other``."""
    big = sorted(((v, k) for k, v in threads.items() if v >= 0.0005), reverse=True)
    rest = sum(threads.values()) - sum(v for v, _ in big)
    parts = [f"{k} {100 * v:.1f}" for v, k in big]
    if rest >= 0.00005:
        parts.append(f"other {100 * rest:.2f}")
    return " · ".join(parts) + " %"


def _cpu_rows(tag: str, p: dict[str, Any], target_nosub: str, target_sub: str) -> list[tuple]:
    """CPU without and with a subscriber (schedstat, the tick figure beside), where it goes."""
    ratio = f" = {p['ratio_to_bare']:.2f}× bare" if "ratio_to_bare" in p else ""
    return [
        (
            f"{tag}: CPU, no subscriber",
            f"{_pct(p['cpu_no_subscriber'], 2)} (ticks {_pct(p['cpu_no_subscriber_ticks'])})",
            target_nosub,
        ),
        (
            f"{tag}: CPU, one subscriber",
            f"{_pct(p['cpu_one_subscriber'], 2)}{ratio} "
            f"(ticks {_pct(p['cpu_one_subscriber_ticks'])})",
            target_sub,
        ),
        (f"{tag}: CPU by thread, no sub", _by_thread(p["cpu_no_subscriber_threads"]), ""),
        (f"{tag}: CPU by thread, one sub", _by_thread(p["cpu_one_subscriber_threads"]), ""),
    ]


def table(r: dict[str, Any]) -> str:
    rows: list[tuple[str, str, str]] = []
    if "bare" in r:
        rows += _cpu_rows("bare Zenoh publisher", r["bare"], "", "")
    for phase in PUBLISHERS:
        if phase not in r:
            continue
        p = r[phase]
        tag = f"{phase} ({r['before_rev']})" if phase == "before" else phase
        targets = phase == "after"
        rows += _cpu_rows(
            tag,
            p,
            f"≤ {_pct(TARGET_NOSUB_CPU)}" if targets else "",
            f"≤ {TARGET_RATIO}× bare" if targets else "",
        )
        rows += [
            (
                f"{tag}: delivered",
                f"{p['tips_delivered']}/{p['packets_sent']} = {_pct(p['delivered_fraction'], 2)}",
                "100 %" if targets else "",
            ),
            (
                f"{tag}: latency p50 / p99 / max",
                f"{p['latency_ms_p50']:.3f} / {p['latency_ms_p99']:.3f} / "
                f"{p['latency_ms_max']:.3f} ms",
                f"≤ {TARGET_P50_MS} / ≤ {TARGET_P99_MS} ms" if targets else "",
            ),
            (
                f"{tag}: hops p50 / p99",
                f"line {p['line_ms_p50']:.3f} / {p['line_ms_p99']:.3f}, "
                f"daemon+Zenoh {p['daemon_zenoh_ms_p50']:.3f} / "
                f"{p['daemon_zenoh_ms_p99']:.3f} ms",
                "",
            ),
        ]
    if "arms" in r:
        m = r["arms"]
        rows += [
            (
                f"{m['arms']} arms: delivered (worst arm)",
                f"{m['tips_delivered']}/{m['packets_sent']}, "
                f"worst {_pct(m['delivered_fraction_min'], 2)}",
                "100 %",
            ),
            (
                f"{m['arms']} arms: CPU, all daemons",
                f"{_pct(m['cpu_total'])} (ticks {_pct(m['cpu_total_ticks'])})",
                "reported",
            ),
            (f"{m['arms']} arms: CPU by thread", _by_thread(m["cpu_total_threads"]), ""),
            (
                f"{m['arms']} arms: CPU, emulators / subscriber",
                f"{_pct(m['cpu_emulators'])} / {_pct(m['cpu_subscriber'])}",
                "",
            ),
            (
                f"{m['arms']} arms: worst p50 / p99",
                f"{m['latency_ms_p50_max']:.3f} / {m['latency_ms_p99_max']:.3f} ms",
                "reported",
            ),
            (
                f"{m['arms']} arms: worst p99 line / daemon+Zenoh",
                f"{m['line_ms_p99_max']:.3f} / {m['daemon_zenoh_ms_p99_max']:.3f} ms",
                "",
            ),
        ]
    if "u_cost" in r:
        rows.append(
            (
                f"tips with u_mm ({r['u_hz']:g} Hz): CPU over after's",
                f"{100 * r['u_cost']:+.1f} % (no subscriber "
                f"{100 * r['u_cost_no_subscriber']:+.1f} %)",
                "< 10 %",
            )
        )
        a = r["after_u"]
        rows.append(("after_u: tips with u_mm", f"{a['tips_with_u']}/{a['tips_received']}", "all"))
    rows.append(("wire time of one packet (floor)", f"{r['wire_time_ms']:.3f} ms", ""))
    rows.append(("load average, start → end", f"{r['load_avg_start']} → {r['load_avg_end']}", ""))
    return figure_table(rows)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="each window (default 10)")
    parser.add_argument("--baud", type=int, default=115200, help="line rate (default 115200)")
    parser.add_argument(
        "--before", default=BEFORE, help=f"git revision of the 'before' daemon (default {BEFORE}); "
        "'' to skip",
    )  # fmt: skip
    parser.add_argument(
        "--rounds", type=int, default=3, help="single-arm phases, interleaved (default 3)"
    )
    parser.add_argument(
        "--u-hz", type=float, default=U_HZ, help=f"after_u's --tip-uncertainty (default {U_HZ:g})"
    )
    parser.add_argument("--arms", type=int, default=8, help="arms of the many-arm phase (0: skip)")
    parser.add_argument(
        "--phases", default=",".join(PHASES), help=f"which phases, comma-separated (default all: "
        f"{','.join(PHASES)})",
    )  # fmt: skip
    parser.add_argument("--bare", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--rate", type=float, default=720.0, help=argparse.SUPPRESS)
    parser.add_argument("--minimal", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--echo", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--port", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.bare:
        return _bare_publisher(args.bare, args.rate)
    if args.minimal:
        return _minimal_loop(args.minimal, args.port, args.baud)
    if args.echo:
        return _echo_loop(args.echo, args.port, args.baud)
    phases = tuple(p.strip() for p in args.phases.split(",") if p.strip())
    unknown = sorted(set(phases) - set(PHASES))
    if unknown:
        parser.error(f"--phases: unknown {', '.join(unknown)}; choose from {', '.join(PHASES)}")
    r = run(args.seconds, args.baud, args.before or None, args.arms, phases, args.rounds, args.u_hz)
    print(json.dumps(r, indent=2))
    print()
    print(table(r))
    return 0 if r["targets_met"] else 1


if __name__ == "__main__":
    sys.exit(main())
