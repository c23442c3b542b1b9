"""The stream path, before and after, beside Zenoh alone: emulator → pty → daemon → subscriber.

Phases, one after another in one run on one machine, each with its own
processes on 127.0.0.1 (an emulator per arm, journalling the moment each
packet's last byte is written; the daemon exactly as deployed, ``python -m
idcmm.daemon run --port <pty>``; this process's Zenoh subscriber, which
stamps each tip on arrival):

* ``bare``: a Zenoh publisher alone (this script's ``--bare`` mode), declared
  as the daemon declares its tip publisher, putting pre-built tip messages of
  the same form at the line's packet rate: the floor of publishing at all;
* ``minimal``: the least a daemon can do (this script's ``--minimal`` mode):
  the driver signs on and starts the stream, then a loop of ``select``,
  ``os.read``, slicing, ``tip_and_stylus_one``, one ``%`` format and one
  ``put`` per packet, no checks: what the daemon is measured against;
* ``before``: the daemon of git revision ``--before`` (default 8939da3, where
  this work started), extracted with ``git archive`` into a temporary package
  tree and run from there;
* ``after``: the daemon of this working tree;
* ``arms``: ``--arms`` emulated arms (default 8), one ``after`` daemon per arm,
  each at line rate, one subscriber session for them all.

Each single-arm phase first measures its process CPU with no subscriber, then
declares one and measures again, with delivery and latency. Figures:

* CPU: the process's user+system time (all threads) over the window / wall
  time, as a fraction of one core; ``ratio_to_bare``: with a subscriber, over
  the bare publisher's with a subscriber;
* delivered: tips received / packets the emulator wrote in the window, each
  tip matched to its packet by (device timer, counts);
* latency: subscriber callback − the emulator's write of the packet's last
  byte (p50, p99, max); ``time.monotonic`` is the system-wide
  CLOCK_MONOTONIC on Linux, so stamps compare across processes.

The machine may be shared: compare the phases of one run (ratios), not
figures of different runs. The single-arm phases run ``--rounds`` times,
interleaved; each CPU figure is the least of its rounds (the round least
disturbed, as ``best_of`` in the other benches; every round is in the JSON),
delivery and latency are over all rounds' tips. Prints JSON, then a readable table.

    python bench/pipeline.py [--seconds 10] [--rounds 3] [--before 8939da3] [--arms 8]
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import io
import json
import multiprocessing as mp
import os
import signal
import socket
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from _common import figure_table

REPO = Path(__file__).resolve().parent.parent
BEFORE = "8939da3"
PACKET_BYTES = 16  # 0x23: header, buttons, timer, six encoder fields
CALIBRATION = "preset:paper-true"
#: The issue's targets (with one subscriber unless said otherwise).
TARGET_RATIO = 1.4
TARGET_NOSUB_CPU = 0.06
TARGET_P50_MS = 0.2
TARGET_P99_MS = 0.5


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


def _bare_publisher(endpoint: str, rate_hz: float) -> int:
    """``--bare``: put pre-built tips at ``rate_hz`` until SIGTERM, as the daemon declares them."""
    import zenoh

    from idcmm.calibration.model import load_preset
    from idcmm.daemon.config import ZenohSettings, zenoh_config_from
    from idcmm.daemon.messages import TipEncoder

    model = load_preset("paper-true")
    encoder = TipEncoder(model.digest())
    messages = []
    for i in range(int(rate_hz)):  # one second of distinct tips, formatted before the clock runs
        joints = (10.0 + i * 0.01, 20.0, 30.0, 40.0, 50.0)
        tip, axis = model.tip_and_stylus_one(joints)
        messages.append(encoder.encode(i, time.time_ns(), i, tip, axis, joints, 0))
    stop = False

    def on_term(*_: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    with zenoh.open(zenoh_config_from(ZenohSettings(listen=[endpoint]))) as session:
        pub = _tip_publisher(session, "bare")
        _notify("READY=1")
        period, n = 1.0 / rate_hz, len(messages)
        put, sleep, mono = pub.put, time.sleep, time.monotonic
        t, i = mono(), 0
        while not stop:
            t += period
            delay = t - mono()
            if delay > 0:
                sleep(delay)
            put(messages[i % n])
            i += 1
        pub.undeclare()
    return 0


def _minimal_loop(endpoint: str, port: str, baud: int) -> int:
    """``--minimal``: the least a daemon can do per packet, to compare the real one against.

    Signs on and starts the stream with the driver, then takes over its port:
    ``select``, ``os.read``, slicing 16-byte packets, ``tip_and_stylus_one``,
    one ``%`` format and one ``put`` per packet; no checks, no events, no status.
    """
    import select

    import zenoh

    from idcmm.calibration.model import load_preset
    from idcmm.daemon.config import ZenohSettings, zenoh_config_from
    from idcmm.daemon.messages import TipEncoder
    from idcmm.driver.arm import Arm
    from idcmm.driver.stream import StreamSettings

    model = load_preset("paper-true")
    fmt = TipEncoder(model.digest())._fmt  # the daemon's own format string
    stop = False

    def on_term(*_: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    arm = Arm(port, baudrate=baud)
    arm.open()
    cpr = arm.info.counts_per_rev  # type: ignore[union-attr]
    arm.start_stream(StreamSettings())
    fd = arm._transport._fd  # type: ignore[union-attr]  # a bench's liberty: the driver's fd
    scale = [360.0 / c for c in cpr[:5]]
    mask = [c - 1 for c in cpr[:5]]
    with zenoh.open(zenoh_config_from(ZenohSettings(listen=[endpoint]))) as session:
        pub = _tip_publisher(session, "minimal")
        put, tip_one, offset = pub.put, model.tip_and_stylus_one, time.time() - time.monotonic()
        buf, seq, ready = b"", 0, False
        while not stop:
            if not select.select([fd], [], [], 0.2)[0]:
                continue
            buf += os.read(fd, 4096)
            t = time.monotonic()
            while len(buf) >= PACKET_BYTES:
                if buf[0] != 0xA3:  # out of step: to the next header
                    buf = buf[1:]
                    continue
                b, buf = buf[:PACKET_BYTES], buf[PACKET_BYTES:]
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
        pub.undeclare()
    arm.close()
    return 0


def _tip_publisher(session: Any, arm: str) -> Any:
    """A tip publisher declared as :class:`idcmm.daemon.publish.Channels` declares it."""
    import zenoh

    from idcmm.daemon.messages import key

    return session.declare_publisher(
        key(arm, "tip"),
        encoding=zenoh.Encoding.APPLICATION_JSON,
        congestion_control=zenoh.CongestionControl.DROP,
    )


def _notify(text: str) -> None:
    path = os.environ.get("NOTIFY_SOCKET")
    if path:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.sendto(text.encode(), path)


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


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

    def cpu(self) -> float:
        return _cpu_seconds(self.proc.pid)


def _start(
    name: str,
    arm: str,
    folder: Path,
    baud: int,
    seed: int,
    tree: Path | None,
    bare_rate: float | None = None,
    minimal: bool = False,
) -> Daemon:
    """An emulator and a daemon (or the bare publisher), ready when it returns."""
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
    if bare_rate is not None:
        cmd = [sys.executable, __file__, "--bare", endpoint, "--rate", str(bare_rate)]
    elif minimal:
        link = str(folder / f"{arm}.pty")
        feed = Feed(link, baud, seed)
        cmd = [sys.executable, __file__, "--minimal", endpoint, "--port", link, "--baud", str(baud)]
    else:
        link = str(folder / f"{arm}.pty")
        feed = Feed(link, baud, seed)
        cmd = [sys.executable, "-m", "idcmm.daemon", "run", "--port", link, "--baud", str(baud),
               "--calibration", CALIBRATION, "--arm", arm, "--listen", endpoint,
               "--no-scouting"]  # fmt: skip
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
    """A measuring window: its bounds and CPU fractions of one core."""

    t0: float
    t1: float
    daemons: list[float]  # each publishing process
    emulators: float  # all the emulator processes together
    subscriber: float  # this process (the subscriber's callbacks)


def _cpu_window(daemons: list[Daemon], seconds: float) -> Window:
    """CPU of the daemons, their emulators and this process over ``seconds``."""
    pids = [d.feed.pid for d in daemons if d.feed is not None]

    def sample() -> tuple[float, list[float], float, float]:
        me = os.times()
        return (
            time.monotonic(),
            [d.cpu() for d in daemons],
            sum(_cpu_seconds(p) for p in pids),
            me.user + me.system,
        )

    t0, d0, e0, s0 = sample()
    time.sleep(seconds)
    t1, d1, e1, s1 = sample()
    wall = t1 - t0
    cpus = [(b - a) / wall for a, b in zip(d0, d1, strict=True)]
    return Window(t0, t1, cpus, (e1 - e0) / wall, (s1 - s0) / wall)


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


def _match(d: Daemon, t_start: float, t_end: float) -> dict[str, float]:
    """Delivery and latency of the tips ``d`` published for packets written in the window."""
    from idcmm.driver.emulator import DEFAULT_COUNTS_PER_REV as CPR

    writes: dict[tuple, list[float]] = {}
    sent = 0
    for t_written, timer, counts in d.journal:
        writes.setdefault((timer, *counts[:5]), []).append(t_written)
        sent += t_start <= t_written < t_end
    latencies = []
    for t_recv, payload in d.received:
        msg = json.loads(payload)
        joints = zip(msg["joint_deg"], CPR, strict=True)
        counts = tuple(round(q * c / 360.0) & 0x3FFF for q, c in joints)
        times = writes.get((msg["t_device"], *counts))
        if not times:
            continue
        i = bisect.bisect_right(times, t_recv) - 1
        if i >= 0 and t_start <= times[i] < t_end:
            latencies.append(t_recv - times[i])
    ms = sorted(x * 1e3 for x in latencies)
    return {
        "packets_sent": sent,
        "tips_delivered": len(ms),
        "delivered_fraction": len(ms) / sent if sent else 0.0,
        "latency_ms_p50": _percentile(ms, 50),
        "latency_ms_p99": _percentile(ms, 99),
        "latency_ms_max": ms[-1] if ms else float("nan"),
        "_ms": ms,  # for combining rounds; not printed
        # what the daemon itself refused or could not decode (since it started)
        "daemon_decode_errors": d.status.get("decode_errors"),
        "daemon_implausible_by": d.status.get("implausible_by"),
        "daemon_reconnects": d.status.get("reconnects"),
    }


# --------------------------------------------------------------------- phases
def single(
    name: str,
    seconds: float,
    baud: int,
    tree: Path | None,
    bare: bool = False,
    minimal: bool = False,
) -> dict[str, Any]:
    """One publisher: CPU with no subscriber, then CPU, delivery and latency with one."""
    with tempfile.TemporaryDirectory(prefix=f"idcmm-bench-{name}-") as tmp:
        rate = baud / 10 / PACKET_BYTES
        d = _start(name, name, Path(tmp), baud, 1, tree, rate if bare else None, minimal)
        try:
            time.sleep(1.0)  # warm-up
            (cpu_nosub,) = _cpu_window([d], seconds).daemons
            with _subscribed([d]):
                w = _cpu_window([d], seconds)
        finally:
            _stop(d)
        t0, t1 = w.t0, w.t1
        out: dict[str, Any] = {
            "seconds": round(t1 - t0, 3),
            "cpu_no_subscriber": cpu_nosub,
            "cpu_one_subscriber": w.daemons[0],
            "cpu_emulator": w.emulators,
            "cpu_subscriber": w.subscriber,
        }
        if bare:
            got = sum(t0 <= t < t1 for t, _ in d.received)
            out["sent_rate_hz"] = rate
            out["delivered_fraction"] = got / (rate * (t1 - t0))
        else:
            out.update(_match(d, t0, t1))
            out["sent_rate_hz"] = out["packets_sent"] / (t1 - t0)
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
        per_arm = [_match(d, w.t0, w.t1) for d in daemons]
        for a in per_arm:
            del a["_ms"]
    return {
        "arms": n,
        "seconds": round(w.t1 - w.t0, 3),
        "cpu_total": sum(w.daemons),
        "cpu_per_daemon": w.daemons,
        "cpu_emulators": w.emulators,
        "cpu_subscriber": w.subscriber,
        "packets_sent": sum(a["packets_sent"] for a in per_arm),
        "tips_delivered": sum(a["tips_delivered"] for a in per_arm),
        "delivered_fraction_min": min(a["delivered_fraction"] for a in per_arm),
        "latency_ms_p50_max": max(a["latency_ms_p50"] for a in per_arm),
        "latency_ms_p99_max": max(a["latency_ms_p99"] for a in per_arm),
        "latency_ms_max": max(a["latency_ms_max"] for a in per_arm),
        "per_arm": per_arm,
    }


PHASES = ("bare", "minimal", "before", "after", "arms")


def _combine(rounds: list[dict[str, Any]]) -> dict[str, Any]:
    """Rounds of one phase as one figure: the least CPU (the round least disturbed by the
    machine's other work, as ``best_of``), every tip's delivery and latency together."""
    out: dict[str, Any] = {
        "cpu_no_subscriber": min(r["cpu_no_subscriber"] for r in rounds),
        "cpu_one_subscriber": min(r["cpu_one_subscriber"] for r in rounds),
        "cpu_one_subscriber_rounds": [round(r["cpu_one_subscriber"], 4) for r in rounds],
        "cpu_no_subscriber_rounds": [round(r["cpu_no_subscriber"], 4) for r in rounds],
    }
    if "packets_sent" in rounds[0]:
        ms = sorted(x for r in rounds for x in r.pop("_ms"))
        sent = sum(r["packets_sent"] for r in rounds)
        out.update(
            packets_sent=sent,
            tips_delivered=len(ms),
            delivered_fraction=len(ms) / sent if sent else 0.0,
            latency_ms_p50=_percentile(ms, 50),
            latency_ms_p99=_percentile(ms, 99),
            latency_ms_max=ms[-1] if ms else float("nan"),
        )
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
) -> dict[str, Any]:
    """The phases in order, the single-arm ones ``rounds`` times over, interleaved."""
    out: dict[str, Any] = {
        "baud": baud,
        "window_s": seconds,
        "wire_time_ms": PACKET_BYTES * 10 / baud * 1e3,
        "cores": os.cpu_count(),
        "load_avg_start": [round(x, 2) for x in os.getloadavg()],
        "before_rev": before,
        "rounds": rounds,
    }
    runs: dict[str, list[dict[str, Any]]] = {}
    with contextlib.ExitStack() as stack:
        tree = stack.enter_context(package_tree(before)) if before and "before" in phases else None
        for _ in range(rounds):
            for phase in ("bare", "minimal", "before", "after"):
                if phase not in phases or (phase == "before" and tree is None):
                    continue
                runs.setdefault(phase, []).append(
                    single(
                        phase,
                        seconds,
                        baud,
                        tree if phase == "before" else None,
                        bare=phase == "bare",
                        minimal=phase == "minimal",
                    )
                )
    for phase, results in runs.items():
        out[phase] = _combine(results)
    for phase in ("minimal", "before", "after"):
        if phase in out and "bare" in out:
            out[phase]["ratio_to_bare"] = (
                out[phase]["cpu_one_subscriber"] / out["bare"]["cpu_one_subscriber"]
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


def table(r: dict[str, Any]) -> str:
    def pct(x: float, digits: int = 1) -> str:
        return f"{100 * x:.{digits}f} %"

    rows: list[tuple[str, str, str]] = []
    if "bare" in r:
        b = r["bare"]
        rows.append(("bare Zenoh publisher, CPU, no subscriber", pct(b["cpu_no_subscriber"]), ""))
        rows.append(("bare Zenoh publisher, CPU, one subscriber", pct(b["cpu_one_subscriber"]), ""))
    for phase in ("minimal", "before", "after"):
        if phase not in r:
            continue
        p = r[phase]
        tag = f"{phase} ({r['before_rev']})" if phase == "before" else phase
        ratio = f" = {p['ratio_to_bare']:.2f}× bare" if "ratio_to_bare" in p else ""
        rows += [
            (
                f"{tag}: CPU, no subscriber",
                pct(p["cpu_no_subscriber"]),
                f"≤ {pct(TARGET_NOSUB_CPU)}",
            ),
            (
                f"{tag}: CPU, one subscriber",
                f"{pct(p['cpu_one_subscriber'])}{ratio}",
                f"≤ {TARGET_RATIO}× bare",
            ),
            (
                f"{tag}: delivered",
                f"{p['tips_delivered']}/{p['packets_sent']} = {pct(p['delivered_fraction'], 2)}",
                "100 %",
            ),
            (
                f"{tag}: latency p50 / p99 / max",
                f"{p['latency_ms_p50']:.3f} / {p['latency_ms_p99']:.3f} / "
                f"{p['latency_ms_max']:.3f} ms",
                f"≤ {TARGET_P50_MS} / ≤ {TARGET_P99_MS} ms",
            ),
        ]
    if "arms" in r:
        m = r["arms"]
        rows += [
            (
                f"{m['arms']} arms: delivered (worst arm)",
                f"{m['tips_delivered']}/{m['packets_sent']}, "
                f"worst {pct(m['delivered_fraction_min'], 2)}",
                "100 %",
            ),
            (f"{m['arms']} arms: CPU, all daemons", pct(m["cpu_total"]), "reported"),
            (
                f"{m['arms']} arms: CPU, emulators / subscriber",
                f"{pct(m['cpu_emulators'])} / {pct(m['cpu_subscriber'])}",
                "",
            ),
            (
                f"{m['arms']} arms: worst p50 / p99",
                f"{m['latency_ms_p50_max']:.3f} / {m['latency_ms_p99_max']:.3f} ms",
                "reported",
            ),
        ]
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
    parser.add_argument("--arms", type=int, default=8, help="arms of the many-arm phase (0: skip)")
    parser.add_argument(
        "--phases", default=",".join(PHASES), help=f"which phases, comma-separated (default all: "
        f"{','.join(PHASES)})",
    )  # fmt: skip
    parser.add_argument("--bare", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--rate", type=float, default=720.0, help=argparse.SUPPRESS)
    parser.add_argument("--minimal", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--port", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.bare:
        return _bare_publisher(args.bare, args.rate)
    if args.minimal:
        return _minimal_loop(args.minimal, args.port, args.baud)
    phases = tuple(p.strip() for p in args.phases.split(",") if p.strip())
    unknown = sorted(set(phases) - set(PHASES))
    if unknown:
        parser.error(f"--phases: unknown {', '.join(unknown)}; choose from {', '.join(PHASES)}")
    r = run(args.seconds, args.baud, args.before or None, args.arms, phases, args.rounds)
    print(json.dumps(r, indent=2))
    print()
    print(table(r))
    return 0 if r["targets_met"] else 1


if __name__ == "__main__":
    sys.exit(main())
