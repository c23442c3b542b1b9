"""Benchmark of the HCI codec and the driver's streaming path.

Figures (printed as one JSON document, then as a table):

* ``codec_packets_per_s``: 0x23 packets (16 bytes) the host parser decodes per
  second from a prepared byte stream fed in 4 KiB chunks (target ≥ 300 000/s,
  i.e. ≥ 400× the 720/s that 115 200 baud carries);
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
``--baseline DIR`` measures a second copy of the driver too, in the same run
(``DIR`` on ``PYTHONPATH`` must hold ``idcmm/driver``, e.g. a ``git archive``
of an older commit with ``idcmm/`` links to its layers), and prints both with
their ratio: on a shared machine only ratios measured together mean much.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _common import best_of, figure_table

CODEC_TARGET = 300_000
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
    need = P.NEED_DATA

    def decode_all() -> tuple[int, int]:
        host = _streaming_host(P)
        decoded = 0
        for chunk in chunks:
            host.receive_data(chunk)
            while host.next_event() is not need:
                decoded += 1
        return decoded, host.decode_errors

    dt, (decoded, errors) = best_of(decode_all, 3)  # the machine is shared: the best of 3
    assert decoded == n_packets and errors == 0, (decoded, errors)
    return {"codec_packets": decoded, "codec_seconds": dt, "codec_packets_per_s": decoded / dt}


def _streaming_host(P: Any) -> Any:
    """A host-side codec that expects streamed packets (either codec's API)."""
    if hasattr(P, "Connection"):  # the h11-shaped codec
        host = P.Connection(P.HOST)
        host.state = P.State.STREAMING
        return host
    host = P.HostConnection()
    host.state = P.HostState.STREAMING
    return host


def serve_emulator(baud: int) -> int:
    """Child process: an emulator on a pty; answers 'count' on stdin with packets sent."""
    from idcmm.driver.emulator import PacketRecord

    records: list[PacketRecord] = []
    try:
        from idcmm.driver.urlhandler.protocol_emulator import emulator_for_url
    except ImportError:  # a baseline driver from before emulator:// built every arm
        from idcmm.driver.emulator import Emulator, WanderingSource

        emu = Emulator(WanderingSource(1), baudrate=baud, seed=1, journal=records.append)
    else:
        url = f"emulator://?preset=wander&seed=1&baud={baud}"
        emu = emulator_for_url(url, journal=records.append)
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
            host = _streaming_host(P)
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


ROWS = (
    ("codec decode rate", "codec_packets_per_s", "{:,.0f} packets/s", f"≥ {CODEC_TARGET:,}/s"),
    ("stream rate", "stream_received_per_s", "{:.1f} packets/s", "line 720/s at 115200"),
    ("received / sent", "stream_received_fraction", "{:.4f}", f"≥ {FRACTION_TARGET}"),
    ("driver CPU share", "driver_cpu_share", "{:.2%} of one core", f"< {CPU_TARGET:.0%}"),
    ("decode errors", "stream_decode_errors", "{}", "0"),
    ("latency median", "latency_median_ms", "{:.3f} ms", ""),
    ("latency p99", "latency_p99_ms", "{:.3f} ms", ""),
    ("latency max", "latency_max_ms", "{:.3f} ms", ""),
)


def table(figures: dict[str, Any]) -> str:
    rows = [(name, fmt.format(figures[key]), target) for name, key, fmt, target in ROWS]
    return figure_table(rows)


def comparison(before: dict[str, Any], after: dict[str, Any]) -> str:
    rows = []
    for name, key, fmt, target in ROWS:
        b, a = before[key], after[key]
        ratio = f"× {a / b:.2f}" if isinstance(b, float) and b else ""
        rows.append((name, f"{fmt.format(b)} → {fmt.format(a)} {ratio}", target))
    return figure_table(rows)


def measure(args: argparse.Namespace) -> dict[str, Any]:
    figures: dict[str, Any] = {
        **bench_codec(args.packets),
        **bench_stream(args.seconds, args.baud),
    }
    figures["targets_met"] = bool(
        figures["codec_packets_per_s"] >= CODEC_TARGET
        and figures["stream_received_fraction"] >= FRACTION_TARGET
        and figures["driver_cpu_share"] < CPU_TARGET
    )
    return figures


def measure_baseline(args: argparse.Namespace) -> dict[str, Any]:
    """The same figures of the driver found on ``args.baseline``, in a child process."""
    env = {**os.environ, "PYTHONPATH": args.baseline}
    cmd = [sys.executable, __file__, "--json", "--seconds", str(args.seconds)]
    cmd += ["--baud", str(args.baud), "--packets", str(args.packets)]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="streaming time (default 5)")
    parser.add_argument("--baud", type=int, default=115200)
    parser.add_argument("--packets", type=int, default=200_000, help="codec packets (200000)")
    parser.add_argument("--serve-emulator", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--baseline", metavar="DIR", help="also measure the driver on DIR")
    parser.add_argument("--json", action="store_true", help="print the JSON figures only")
    args = parser.parse_args(argv)
    if args.serve_emulator:
        return serve_emulator(args.baud)
    if args.baseline:
        before = measure_baseline(args)
        after = measure(args)
        print(json.dumps({"before": before, "after": after}, indent=2))
        print()
        print(comparison(before, after))
        return 0
    figures = measure(args)
    print(json.dumps(figures, indent=2))
    if not args.json:
        print()
        print(table(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
