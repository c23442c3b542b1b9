"""The stream-path bench's own arithmetic (``bench/pipeline.py``): CPU from schedstat, latency hops.

The bench measures; these check what it computes from what it reads, against
hand-worked numbers and, for the parsing of ``/proc``, against the kernel's
per-thread CPU clock read another way (``time.thread_time_ns``).
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
import threading
import time
from pathlib import Path

import pytest

from idcmm.driver.emulator import DEFAULT_COUNTS_PER_REV as CPR

ROOT = Path(__file__).resolve().parents[2]
# The bench scripts import their shared helpers (bench/_common.py) as a script would.
sys.path.insert(0, str(ROOT / "bench"))
_spec = importlib.util.spec_from_file_location(
    "idcmm_bench_pipeline", ROOT / "bench" / "pipeline.py"
)
assert _spec is not None and _spec.loader is not None
pipeline = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = pipeline
_spec.loader.exec_module(pipeline)

MS = 1e-3


def test_schedstat_field_one_is_ns_on_cpu() -> None:
    assert pipeline.parse_schedstat("27618869 16954397 103\n") == 27618869


@pytest.mark.parametrize(
    ("tid", "comm", "group"),
    [
        (100, "python3", "main"),
        (101, "rx-3", "rx"),
        (102, "tx-0", "tx"),
        (103, "python3", "python3"),
    ],
)
def test_threads_grouped_by_name_without_pool_index(tid: int, comm: str, group: str) -> None:
    assert pipeline.thread_group(100, tid, comm) == group


def _sample(ticks_s: float, threads: dict[int, tuple[str, int]]) -> object:
    return pipeline.CpuSample(100, ticks_s, threads)


def test_cpu_use_counts_new_threads_whole_and_reports_gone_and_reused_ones() -> None:
    a = _sample(1.00, {100: ("main", 1_000_000_000), 101: ("tx", 300_000_000), 102: ("rx", 7)})
    b = _sample(
        1.60,
        {
            100: ("main", 1_800_000_000),  # +0.8 s
            101: ("tx", 500_000_000),  # +0.2 s
            # 102 (rx) ended: its time after ``a`` is lost
            103: ("net", 40_000_000),  # born in the window: 0.04 s, all of it
        },
    )
    use = pipeline.cpu_use([a, b], 2.0)
    assert use.threads == pytest.approx({"main": 0.4, "tx": 0.1, "net": 0.02, "rx": 0.0})
    assert use.cpu == pytest.approx(0.52)
    assert use.ticks == pytest.approx(0.30)
    assert (use.threads_new, use.threads_gone) == (1, 1)
    figures = use.figures("cpu_x")
    assert figures["cpu_x_minus_ticks"] == pytest.approx(0.22)

    # a tid reused by another thread: not a difference, a gone thread and a new one
    reused = pipeline.cpu_use([a, _sample(1.0, {102: ("app", 60_000_000)})], 2.0)
    assert reused.threads == pytest.approx({"main": 0, "tx": 0, "rx": 0, "app": 0.03})
    assert (reused.threads_new, reused.threads_gone) == (1, 3)


def test_samples_through_the_window_keep_a_gone_threads_time_until_its_last_sighting() -> None:
    a = _sample(0.0, {100: ("main", 0), 101: ("tx", 100_000_000), 102: ("rx", 0)})
    mid = _sample(0.0, {100: ("main", 50_000_000), 101: ("tx", 300_000_000), 102: ("rx", 90)})
    # tx's tid is reused by another tx thread, which has run 10 ms by the end
    end = _sample(0.0, {100: ("main", 100_000_000), 101: ("tx", 10_000_000)})
    use = pipeline.cpu_use([a, mid, end], 1.0)
    assert use.threads == pytest.approx({"main": 0.1, "tx": 0.2 + 0.01, "rx": 90e-9})
    assert (use.threads_new, use.threads_gone) == (1, 2)


def test_cpu_use_sums_across_processes_by_thread_name() -> None:
    one = pipeline.CpuUse(0.3, 0.3, {"main": 0.2, "tx": 0.1}, 0, 1)
    two = pipeline.CpuUse(0.5, 0.4, {"main": 0.4, "rx": 0.1}, 2, 0)
    both = pipeline.NO_CPU + one + two
    assert both.threads == pytest.approx({"main": 0.6, "tx": 0.1, "rx": 0.1})
    assert (both.cpu, both.ticks) == pytest.approx((0.8, 0.7))
    assert (both.threads_new, both.threads_gone) == (2, 1)


def _spin(seconds: float) -> int:
    """Burn ``seconds`` of this thread's CPU; the ns it took by the thread's own CPU clock."""
    t0 = time.thread_time_ns()
    while time.thread_time_ns() - t0 < seconds * 1e9:
        pass
    return time.thread_time_ns() - t0


def test_sample_cpu_reads_the_main_thread_of_a_real_process() -> None:
    pid = os.getpid()
    a = pipeline.sample_cpu(pid)
    t0 = time.monotonic()
    spun = _spin(0.15)
    b = pipeline.sample_cpu(pid)
    wall = time.monotonic() - t0
    use = pipeline.cpu_use([a, b], wall)
    # what it spun (schedstat may lag a running thread by a scheduler tick)
    assert use.threads["main"] * wall == pytest.approx(spun * 1e-9, abs=0.02)
    assert use.ticks * wall == pytest.approx(spun * 1e-9, abs=0.03)  # 10 ms ticks, both ends


def test_a_thread_alive_at_both_samples_is_counted_under_its_name() -> None:
    pid = os.getpid()
    go, done = threading.Event(), threading.Event()
    spun: list[int] = []

    def work() -> None:
        go.wait()
        spun.append(_spin(0.15))
        done.wait()

    worker = threading.Thread(target=work)
    worker.start()
    try:
        a = pipeline.sample_cpu(pid)
        t0 = time.monotonic()
        go.set()
        while not spun:
            time.sleep(0.01)
        b = pipeline.sample_cpu(pid)
        wall = time.monotonic() - t0
    finally:
        done.set()
        worker.join()
    use = pipeline.cpu_use([a, b], wall)
    comm = Path(f"/proc/{pid}/comm").read_text().strip()  # Python 3.11 threads inherit it
    assert use.threads[comm] * wall == pytest.approx(spun[0] * 1e-9, abs=0.02)
    assert use.threads["main"] * wall < 0.05  # main slept


def test_hops_of_a_hand_worked_tip() -> None:
    offset = 1_700_000_000.5  # wall - monotonic; x 1e9 is exact in binary
    t_written, t_recv = 100.0, 100.0008
    t_ns = 1_700_000_100_500_300_000  # read at 100.0003, + offset, in ns, by hand
    line, onward = pipeline.split_hops(t_written, t_ns, t_recv, offset)
    assert line == pytest.approx(0.3 * MS, abs=1e-9)
    assert onward == pytest.approx(0.5 * MS, abs=1e-9)


def _tip(t_ns: int, timer: int, counts: tuple[int, ...]) -> bytes:
    joint = [c * 360.0 / n for c, n in zip(counts, CPR, strict=True)]
    return json.dumps({"t_ns": t_ns, "t_device": timer, "joint_deg": joint}).encode()


def test_match_splits_each_tip_at_its_read_stamp() -> None:
    offset = 1_700_000_000.0
    counts_a, counts_b, counts_c = (1, 2, 3, 4, 5), (1, 2, 3, 4, 6), (9, 9, 9, 9, 9)
    d = pipeline.Daemon("after", "after", "tcp/127.0.0.1:1", None, None)  # type: ignore[arg-type]
    d.journal = [
        (10.000, 5, (*counts_a, 8416)),
        (10.002, 6, (*counts_b, 8416)),
        (10.004, 7, (*counts_c, 8416)),  # written after the window closed
        (9.000, 8, (*counts_a, 8416)),  # written before it opened
    ]
    d.received = [
        (10.0010, _tip(1_700_000_010_000_400_000, 5, counts_a)),  # read +0.4 ms, recv +1.0 ms
        # the echo loop's form: counts as sent instead of joint angles
        (
            10.0025,
            json.dumps(
                {"t_ns": 1_700_000_010_002_100_000, "t_device": 6, "counts": counts_b}
            ).encode(),
        ),
        (10.0050, _tip(1_700_000_010_004_100_000, 7, counts_c)),  # packet written too late
        (10.0100, _tip(1_700_000_010_004_100_000, 7, (9, 9, 9, 9, 8))),  # no such packet
    ]
    out = pipeline._match(d, 9.5, 10.003, offset)
    assert (out["packets_sent"], out["tips_delivered"]) == (2, 2)
    assert sorted(out["_ms"]) == pytest.approx([0.5, 1.0], abs=1e-6)
    assert sorted(out["_line_ms"]) == pytest.approx([0.1, 0.4], abs=1e-6)
    assert sorted(out["_onward_ms"]) == pytest.approx([0.4, 0.6], abs=1e-6)
    assert out["line_ms_min"] == pytest.approx(0.1, abs=1e-6)


def test_rounds_combine_cpu_from_the_least_round_and_latency_from_all() -> None:
    def round_(cpu_sub: float, main: float, ms: list[float]) -> dict[str, object]:
        use = pipeline.CpuUse(cpu_sub, cpu_sub + 0.001, {"main": main, "tx": cpu_sub - main}, 0, 0)
        nosub = pipeline.CpuUse(0.05, 0.05, {"main": 0.05}, 0, 0)
        return {
            **nosub.figures("cpu_no_subscriber"),
            **use.figures("cpu_one_subscriber"),
            "clock_offset_drift_us": 0.2,
            "packets_sent": len(ms),
            "matched_by_arrival": 1,
            "_ms": ms,
            "_line_ms": [x / 4 for x in ms],
            "_onward_ms": [3 * x / 4 for x in ms],
        }

    out = pipeline._combine([round_(0.12, 0.08, [0.4, 0.5]), round_(0.10, 0.07, [0.3, 2.0])])
    assert out["cpu_one_subscriber"] == 0.10
    assert out["cpu_one_subscriber_threads"] == pytest.approx({"main": 0.07, "tx": 0.03})
    assert out["cpu_one_subscriber_rounds"] == [0.12, 0.10]
    assert (out["packets_sent"], out["tips_delivered"]) == (4, 4)
    assert out["latency_ms_max"] == 2.0
    assert out["matched_by_arrival"] == 2
    assert out["line_ms_p99"] == pytest.approx(0.5)


def test_two_packets_of_one_key_each_get_their_own_tip() -> None:
    """An arm at rest, the emulator starved: two packets with one timer and the same counts,
    1.4 ms apart; the first one's tip, read before the second was written, arrives after."""
    offset = 1_700_000_000.0
    counts = (1, 2, 3, 4, 5)
    d = pipeline.Daemon("after", "after", "tcp/127.0.0.1:1", None, None)  # type: ignore[arg-type]
    d.journal = [(10.0000, 5, (*counts, 8416)), (10.0014, 5, (*counts, 8416))]
    d.received = [
        (10.0020, _tip(1_700_000_010_000_300_000, 5, counts)),  # read at 10.0003
        (10.0024, _tip(1_700_000_010_001_600_000, 5, counts)),  # read at 10.0016
    ]
    out = pipeline._match(d, 9.0, 11.0, offset)
    assert out["tips_delivered"] == 2
    assert out["_ms"] == pytest.approx([2.0, 1.0], abs=1e-6)
    assert out["_line_ms"] == pytest.approx([0.3, 0.2], abs=1e-6)
    assert out["line_ms_min"] > 0

    # one tip published twice is delivered once
    d.received.append((10.0030, d.received[1][1]))
    assert pipeline._match(d, 9.0, 11.0, offset)["tips_delivered"] == 2


def test_a_stamp_before_its_packet_is_still_delivered_matched_by_arrival() -> None:
    offset = 1_700_000_000.0
    d = pipeline.Daemon("after", "after", "tcp/127.0.0.1:1", None, None)  # type: ignore[arg-type]
    d.journal = [(10.0000, 5, (1, 2, 3, 4, 5, 8416))]
    # the publisher's offset taken across a 0.2 ms preemption: its stamp 0.1 ms before the write
    d.received = [(10.0005, _tip(1_700_000_009_999_900_000, 5, (1, 2, 3, 4, 5)))]
    out = pipeline._match(d, 9.0, 11.0, offset)
    assert (out["tips_delivered"], out["matched_by_arrival"]) == (1, 1)
    assert out["_ms"] == pytest.approx([0.5], abs=1e-6)
    assert out["line_ms_min"] == pytest.approx(-0.1, abs=1e-6)
