"""The whole pipeline: emulator → pseudo-terminal → ``idcmmd run`` → Zenoh → subscriber.

Three processes on 127.0.0.1: the emulator (the paper arm at 115 200 baud on
a pseudo-terminal, journalling the moment each packet's last byte is
written), the daemon (``idcmmd run --port <pty>``, exactly as deployed), and
this process, whose Zenoh subscriber stamps each tip on arrival. Each tip is
matched to its packet by (device timer, counts), so the figures are:

* delivered: tips received / packets the emulator sent (target ≥ 99 %);
* daemon CPU: its user+system time over the window / wall time (target ≤ 25 %
  of one core at line rate);
* latency: subscriber callback − emulator write of the last byte (p50, p99,
  max; target p99 ≤ 2 ms), beside the physical floor, the packet's own time
  on the wire (which is already spent when the clock starts).

``time.monotonic`` is the system-wide CLOCK_MONOTONIC on Linux, so stamps
compare across processes. Prints JSON, then a readable table.

    python bench/pipeline.py [--seconds 30] [--baud 115200]
"""

from __future__ import annotations

import argparse
import bisect
import json
import multiprocessing as mp
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PACKET_BYTES = 16  # 0x23: header, buttons, timer, six encoder fields


def _emulator(link: str, baud: int, conn) -> None:
    """Child process: serve the paper arm until told to stop, then send the journal back."""
    from idcmm.daemon.emulated import build_emulator

    journal: list[tuple[float, bytes, tuple[int, ...]]] = []
    emu = build_emulator("paper", seed=1, baudrate=baud)
    emu.journal = lambda r: journal.append((r.t_written, r.data, r.counts))
    emu.serve_pty(link=link)
    conn.send("ready")
    conn.recv()
    emu.stop()
    conn.send(journal)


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


def run(seconds: float, baud: int) -> dict:
    import zenoh

    from idcmm.daemon.config import ZenohSettings, zenoh_config_from

    tmp = Path(tempfile.mkdtemp(prefix="idcmm-bench-"))
    link = str(tmp / "arm")
    ctx = mp.get_context("spawn")
    parent, child_end = ctx.Pipe()
    emu = ctx.Process(target=_emulator, args=(link, baud, child_end), daemon=True)
    emu.start()
    assert parent.poll(30) and parent.recv() == "ready", "the emulator did not start"

    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp / "notify"))
    notify.settimeout(30)
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "NOTIFY_SOCKET": str(tmp / "notify")}
    log = (tmp / "daemon.log").open("w+")  # a file, not a pipe nobody reads while it runs
    daemon = subprocess.Popen(
        [sys.executable, "-m", "idcmm.daemon", "run", "--port", link, "--baud", str(baud),
         "--calibration", "preset:paper-true", "--listen", ep],
        env=env,
        stderr=log,
    )  # fmt: skip
    try:
        while b"READY=1" not in notify.recv(4096):
            pass
        received: list[tuple[float, bytes]] = []
        conf = zenoh_config_from(ZenohSettings(listen=[], connect=[ep]))  # as `idcmmd watch`
        mono = time.monotonic
        with zenoh.open(conf) as session:
            sub = session.declare_subscriber(
                "idcmm/arm0/tip", lambda s: received.append((mono(), s.payload.to_bytes()))
            )
            deadline = mono() + 10
            while not received and mono() < deadline:
                time.sleep(0.01)
            time.sleep(1.0)  # warm-up
            t_start, cpu_start = mono(), _cpu_seconds(daemon.pid)
            time.sleep(seconds)
            t_end, cpu_end = mono(), _cpu_seconds(daemon.pid)
            time.sleep(0.2)  # let the last tips of the window arrive
            sub.undeclare()
    finally:
        daemon.send_signal(signal.SIGTERM)
        t_term = time.monotonic()
        daemon.wait(timeout=10)
        stop_s = time.monotonic() - t_term
        log.seek(0)
        err = log.read()
        parent.send("stop")
        journal = parent.recv() if parent.poll(30) else []
        emu.join(10)
        notify.close()
    if daemon.returncode != 0:
        raise SystemExit(f"the daemon exited {daemon.returncode}:\n{err}")

    # match tips to packets by (timer, counts); the latest write before arrival wins
    from idcmm.driver.emulator import DEFAULT_COUNTS_PER_REV as CPR

    writes: dict[tuple, list[float]] = {}
    sent_in_window = 0
    for t_written, data, counts in journal:
        timer = data[2] << 7 | data[3]
        writes.setdefault((timer, *counts[:5]), []).append(t_written)
        if t_start <= t_written < t_end:
            sent_in_window += 1
    latencies = []
    for t_recv, payload in received:
        msg = json.loads(payload)
        joints = zip(msg["joint_deg"], CPR, strict=True)
        counts = tuple(round(q * c / 360.0) & 0x3FFF for q, c in joints)
        times = writes.get((msg["t_device"], *counts))
        if not times:
            continue
        i = bisect.bisect_right(times, t_recv) - 1
        if i >= 0 and t_start <= times[i] < t_end:
            latencies.append(t_recv - times[i])
    latencies.sort()
    ms = [x * 1e3 for x in latencies]
    return {
        "seconds": round(t_end - t_start, 3),
        "baud": baud,
        "packets_sent": sent_in_window,
        "tips_delivered": len(latencies),
        "delivered_fraction": len(latencies) / sent_in_window if sent_in_window else 0.0,
        "sent_rate_hz": sent_in_window / (t_end - t_start),
        "daemon_cpu_fraction_of_one_core": (cpu_end - cpu_start) / (t_end - t_start),
        "latency_ms_p50": _percentile(ms, 50),
        "latency_ms_p99": _percentile(ms, 99),
        "latency_ms_max": ms[-1] if ms else float("nan"),
        "wire_time_ms": PACKET_BYTES * 10 / baud * 1e3,
        "daemon_stop_s": stop_s,
        "targets": {"delivered_fraction": ">= 0.99", "daemon_cpu": "<= 0.25", "p99_ms": "<= 2"},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--baud", type=int, default=115200)
    args = parser.parse_args()
    r = run(args.seconds, args.baud)
    print(json.dumps(r, indent=2))
    rows = [
        ("window", f"{r['seconds']:.1f} s at {r['baud']} baud"),
        ("packets sent", f"{r['packets_sent']} ({r['sent_rate_hz']:.1f}/s)"),
        ("tips delivered", f"{r['tips_delivered']} ({100 * r['delivered_fraction']:.2f} %)"),
        ("daemon CPU", f"{100 * r['daemon_cpu_fraction_of_one_core']:.1f} % of one core"),
        ("latency p50", f"{r['latency_ms_p50']:.3f} ms"),
        ("latency p99", f"{r['latency_ms_p99']:.3f} ms"),
        ("latency max", f"{r['latency_ms_max']:.3f} ms"),
        ("wire time (floor)", f"{r['wire_time_ms']:.3f} ms per {PACKET_BYTES}-byte packet"),
        ("SIGTERM to exit", f"{r['daemon_stop_s']:.2f} s"),
    ]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")


if __name__ == "__main__":
    main()
