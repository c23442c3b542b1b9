"""Benchmark of the HCI codec and the driver's streaming path.

Figures (printed as one JSON document, then as a table):

* ``codec_packets_per_s``: 0x23 packets (16 bytes) the host parser decodes per
  second from a prepared byte stream fed in 4 KiB chunks (target ≥ 50 000/s,
  i.e. ≥ 50× the 720/s that 115 200 baud carries);
* ``stream_received_fraction``: packets the driver delivered over packets the
  emulator sent, streaming 0x23 at a fixed rate over a pseudo-terminal at
  115 200 baud (target ≥ 0.95). The emulator's count is read over a pipe at
  the start and after the stream is cancelled, so the figure is good to about
  one packet in the few thousand sent;
* ``driver_cpu_share``: CPU time of the driver's process over wall time while
  it streams (target < 0.15 of one core). The emulator runs in a separate
  process so its pacing and packet building are not counted;
* ``latency_*_ms``: from the moment the emulator wrote a packet's last byte
  (its journal, CLOCK_MONOTONIC is shared between processes) to the
  ``JointReading.t`` the driver stamped on it; packets matched by timer and counts.

Run from the repository root: ``python bench/protocol.py [--seconds S]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import figure_table

CODEC_TARGET = 50_000
FRACTION_TARGET = 0.95
CPU_TARGET = 0.15


def bench_codec(n_packets: int = 200_000) -> dict[str, float]:
    from idcmm.driver import protocol as P

    packets = [
        P.build_packet(0x23, i & 3, [(i * k * 37) & 0x3FFF for k in range(1, 7)], timer=i)
        for i in range(4096)
    ]
    stream = b"".join(packets[i % len(packets)] for i in range(n_packets))
    chunks = [stream[i : i + 4096] for i in range(0, len(stream), 4096)]
    host = P.HostConnection()
    host.state = P.HostState.STREAMING
    need = P.NEED_DATA
    decoded = 0
    t0 = time.perf_counter()
    for chunk in chunks:
        host.receive_data(chunk)
        while host.next_event() is not need:
            decoded += 1
    dt = time.perf_counter() - t0
    assert decoded == n_packets and host.decode_errors == 0, (decoded, host.decode_errors)
    return {"codec_packets": decoded, "codec_seconds": dt, "codec_packets_per_s": decoded / dt}


def serve_emulator(baud: int) -> int:
    """Child process: an emulator on a pty; answers 'count' on stdin with packets sent."""
    from idcmm.driver.emulator import Emulator, PacketRecord, WanderingSource

    records: list[PacketRecord] = []
    emu = Emulator(WanderingSource(1), baudrate=baud, seed=1, journal=records.append)
    print(emu.serve_pty(), flush=True)
    for line in sys.stdin:
        word, _, arg = line.strip().partition(" ")
        if word == "count":
            print(emu.packets_sent, flush=True)
        elif word == "dump":  # (packet bytes, t_written) of every standard packet
            Path(arg).write_text(json.dumps([[r.data.hex(), r.t_written] for r in records]))
            print("ok", flush=True)
        elif word == "quit":
            break
    emu.stop()
    return 0


def bench_stream(seconds: float, baud: int) -> dict[str, float]:
    from idcmm.driver.arm import Arm, JointReading

    child = subprocess.Popen(
        [sys.executable, __file__, "--serve-emulator", "--baud", str(baud)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert child.stdin is not None and child.stdout is not None

    def count() -> int:
        child.stdin.write("count\n")
        child.stdin.flush()
        return int(child.stdout.readline())

    try:
        path = child.stdout.readline().strip()
        arm = Arm(path, baudrate=baud, timeout=1.0)
        arm.open()
        arm.start_stream()
        arm.next_event(1.0)
        sent0 = count()
        received = 0
        arrivals: list[tuple[int | None, tuple[int, ...], float]] = []
        cpu0, wall0 = time.process_time(), time.perf_counter()
        while time.perf_counter() - wall0 < seconds:
            ev = arm.next_event(1.0)
            if isinstance(ev, JointReading):
                received += 1
                arrivals.append((ev.t_device, ev.counts, ev.t))
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        errors = arm.stats.decode_errors
        arm.stop_stream()  # packets in flight now are dropped: counted as lost
        sent = count() - sent0 - 1  # less the cancel's 0x80 reply
        with tempfile.TemporaryDirectory() as tmp:
            dump = Path(tmp) / "journal.json"
            child.stdin.write(f"dump {dump}\n")
            child.stdin.flush()
            child.stdout.readline()
            written = json.loads(dump.read_text())
        arm.close()
        child.stdin.write("quit\n")
        child.stdin.flush()
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
    # latency: the emulator's t_written (CLOCK_MONOTONIC is system-wide) to the reading's t
    from idcmm.driver import protocol as P

    sent_at: dict[tuple[int | None, tuple[int, ...]], float] = {}
    for hex_data, t_written in written:
        data = bytes.fromhex(hex_data)
        if data[0] == 0xA3:
            host = P.HostConnection()
            host.state = P.HostState.STREAMING
            host.receive_data(data)
            pkt = host.next_event()
            sent_at[(pkt.timer, pkt.encoders)] = t_written  # type: ignore[union-attr]
    lat = sorted(t - sent_at[(td, c)] for td, c, t in arrivals if (td, c) in sent_at)
    line_rate = baud / 10 / 16
    return {
        "latency_matched": len(lat),
        "latency_median_ms": 1e3 * lat[len(lat) // 2] if lat else float("nan"),
        "latency_p99_ms": 1e3 * lat[int(0.99 * (len(lat) - 1))] if lat else float("nan"),
        "latency_max_ms": 1e3 * lat[-1] if lat else float("nan"),
        "stream_seconds": wall,
        "stream_baud": baud,
        "stream_line_rate_packets_per_s": line_rate,
        "stream_sent": sent,
        "stream_received": received,
        "stream_received_per_s": received / wall,
        "stream_received_fraction": received / sent if sent else 0.0,
        "stream_decode_errors": errors,
        "driver_cpu_seconds": cpu,
        "driver_cpu_share": cpu / wall,
    }


def table(figures: dict[str, float]) -> str:
    rows = [
        (
            "codec decode rate",
            f"{figures['codec_packets_per_s']:,.0f} packets/s",
            f"≥ {CODEC_TARGET:,}/s",
        ),
        (
            "stream rate",
            f"{figures['stream_received_per_s']:.1f} packets/s "
            f"(line {figures['stream_line_rate_packets_per_s']:.1f}/s)",
            "",
        ),
        (
            "received / sent",
            f"{figures['stream_received']}/{figures['stream_sent']} = "
            f"{figures['stream_received_fraction']:.4f}",
            f"≥ {FRACTION_TARGET}",
        ),
        (
            "driver CPU share",
            f"{100 * figures['driver_cpu_share']:.2f} % of one core",
            f"< {100 * CPU_TARGET:.0f} %",
        ),
        ("decode errors", f"{figures['stream_decode_errors']}", "0"),
        (
            "latency write→reading",
            f"median {figures['latency_median_ms']:.3f} ms, p99 {figures['latency_p99_ms']:.3f}"
            f" ms, max {figures['latency_max_ms']:.3f} ms",
            "",
        ),
    ]
    return figure_table(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="streaming time (default 5)")
    parser.add_argument("--baud", type=int, default=115200)
    parser.add_argument("--packets", type=int, default=200_000, help="codec packets (200000)")
    parser.add_argument("--serve-emulator", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.serve_emulator:
        return serve_emulator(args.baud)
    figures = {**bench_codec(args.packets), **bench_stream(args.seconds, args.baud)}
    figures["targets_met"] = bool(
        figures["codec_packets_per_s"] >= CODEC_TARGET
        and figures["stream_received_fraction"] >= FRACTION_TARGET
        and figures["driver_cpu_share"] < CPU_TARGET
    )
    print(json.dumps(figures, indent=2))
    print()
    print(table(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
