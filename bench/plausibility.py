"""The driver's plausibility filter alone, before and after, on synthetic streams with known damage.

A stream of 0x23 packets at 720/s (a joint swinging at up to 90°/s, well within
the speed limit) is built with the device clock off by ``--ppm``, two kinds of
delay a shared machine gives, and single-bit timer flips; both filters judge
the same packets, so the figures compare exactly. Delays: the *device* side
(an emulator starved of CPU) pauses for 20-80 ms now and then, its timer
running on; the *reader* (the daemon) stalls for 10-100 ms now and then, the
packets that arrived meanwhile read in one go, stamped at its end. Figures
(JSON, then a table), each for ``before`` (the filter of git revision
``--before``) and ``after`` (this tree's). A filter with the one-packet
look-ahead (its ``check`` takes ``next_timer``) is told the next packet's timer
when both were read in one go, as the driver tells it:

* ``genuine_refused``: undamaged packets refused (target 0);
* ``flips_caught_bit5plus``: flips of timer bit 5 or above refused (target all);
* ``flips_caught_bit0to4``: flips of bits 0-4 refused (within the slack: few);
* ``successors_refused``: genuine packets right after a flipped one, refused;
* ``check_us``: the cost of one ``check`` call (the least of ``--repeat``
  passes over the undamaged stream; the machine may be shared, so compare the
  two of one run).

Run from the repository root: ``python bench/plausibility.py [--seconds 60] [--seed 1]``.
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import random
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from _common import figure_table

from idcmm.driver import plausibility
from idcmm.driver.protocol import LAYOUTS

CPR = (16384, 16384, 8192, 4096, 4096)
HEADER = 0xA3  # 0x23 streamed: timer and six encoder fields
RATE_HZ = 720.0
#: Per packet, the chance that the device pauses, and that the reader stalls.
DEVICE_PAUSE_P = 1 / 2000
READER_STALL_P = 1 / 500
#: Per packet, the chance its timer has one bit flipped.
FLIP_P = 1 / 200

Packet = tuple[int, tuple[int, ...], float]  # timer, counts, host read time


def stream(seconds: float, ppm: float, rng: random.Random) -> list[Packet]:
    """Genuine packets: sent at the line's rate (with device pauses), read with stalls."""
    out: list[Packet] = []
    send = 0.0
    reader_free = 0.0  # the reader is stalled until then
    t = 0.0  # the last read
    tick_hz = 900.0 * (1 + ppm * 1e-6)
    while send < seconds:
        if rng.random() < DEVICE_PAUSE_P:
            send += rng.uniform(0.02, 0.08)
        arrival = send + 0.0001
        if rng.random() < READER_STALL_P:
            reader_free = max(reader_free, arrival) + rng.uniform(0.01, 0.1)
        t = max(arrival, reader_free, t)
        angle = 90.0 / (2 * math.pi * 0.5) * math.sin(2 * math.pi * 0.5 * send)  # ≤ 90°/s
        j0 = round(angle / 360.0 * CPR[0]) & 0x3FFF
        counts = (j0, 2000, 3000, 500, 700, 8416)
        out.append((int(send * tick_hz) & 0x3FFF, counts, 100.0 + t))
        send += 1.0 / RATE_HZ
    return out


def flipped(packets: list[Packet], rng: random.Random) -> tuple[list[Packet], dict[int, int]]:
    """A copy with single-bit timer flips, and which packets carry them (index: bit)."""
    out = list(packets)
    flips: dict[int, int] = {}
    for k in range(1, len(out)):
        if rng.random() < FLIP_P and k - 1 not in flips:
            bit = rng.randrange(14)
            timer, counts, t = out[k]
            out[k] = (timer ^ (1 << bit), counts, t)
            flips[k] = bit
    return out, flips


def looks_ahead(filter_class: Any) -> bool:
    """Does this filter's ``check`` take the next packet's timer (the look-ahead)?"""
    return "next_timer" in inspect.signature(filter_class.check).parameters


def verdicts(filter_class: Any, packets: list[Packet]) -> list[str | None]:
    """One fresh filter's verdict on each packet, in order.

    A filter with the look-ahead is told the timer of the next packet when that
    one was read in the same read (the same host time), as the driver tells it.
    """
    f = filter_class(CPR, supported_buttons=0x03, baudrate=115200)
    if not looks_ahead(filter_class):
        return [f.check(HEADER, 0, timer, counts, t) for timer, counts, t in packets]
    out = []
    last = len(packets) - 1
    for k, (timer, counts, t) in enumerate(packets):
        after = packets[k + 1][0] if k < last and packets[k + 1][2] == t else None
        out.append(f.check(HEADER, 0, timer, counts, t, True, after))
    return out


def cost_us(filter_class: Any, packets: list[Packet], repeat: int) -> float:
    """Microseconds a ``check`` call, the least of ``repeat`` passes over ``packets``.

    The look-ahead's argument is passed as the driver passes it, None for a
    packet read alone (nearly all of them), so both filters do a packet's work.
    """
    best = float("inf")
    ahead = looks_ahead(filter_class)
    for _ in range(repeat):
        f = filter_class(CPR, supported_buttons=0x03, baudrate=115200)
        check = f.check
        t0 = time.perf_counter()
        if ahead:
            for timer, counts, t in packets:
                check(HEADER, 0, timer, counts, t, True, None)
        else:
            for timer, counts, t in packets:
                check(HEADER, 0, timer, counts, t, True)
        best = min(best, time.perf_counter() - t0)
    return best / len(packets) * 1e6


def filter_at(revision: str) -> Any:
    """``PlausibilityFilter`` of ``driver/plausibility.py`` at a git revision."""
    src = subprocess.run(
        ["git", "show", f"{revision}:driver/plausibility.py"],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parent.parent,
    ).stdout
    namespace: dict[str, Any] = {"__name__": "plausibility_before", "LAYOUTS": LAYOUTS}
    code = compile(src.replace("from .protocol import LAYOUTS\n", ""), revision, "exec")
    exec(code, namespace)  # the module's one import given from this tree
    return namespace["PlausibilityFilter"]


def measure(
    filter_class: Any,
    genuine: list[Packet],
    damaged: list[Packet],
    flips: dict[int, int],
    repeat: int,
) -> dict[str, Any]:
    """The figures of one filter on the genuine and the damaged stream."""
    clean = verdicts(filter_class, genuine)
    dirty = verdicts(filter_class, damaged)
    high = [k for k, b in flips.items() if b >= 5]
    low = [k for k, b in flips.items() if b < 5]
    after = [k + 1 for k in flips if k + 1 < len(damaged)]  # never flipped: see flipped()
    return {
        "genuine_refused": sum(v is not None for v in clean),
        "genuine_refused_by": {r: clean.count(r) for r in sorted({v for v in clean if v})},
        "flips_caught_bit5plus": [sum(dirty[k] is not None for k in high), len(high)],
        "flips_caught_bit0to4": [sum(dirty[k] is not None for k in low), len(low)],
        "successors_refused": [sum(dirty[k] is not None for k in after), len(after)],
        "check_us": round(cost_us(filter_class, genuine, repeat), 3),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="stream length (default 60)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--ppm", type=float, default=100.0, help="device clock error (100)")
    parser.add_argument("--repeat", type=int, default=5, help="timing passes (default 5)")
    parser.add_argument(
        "--before", default="2c9b918", help="git revision of the 'before' filter (default 2c9b918)"
    )
    args = parser.parse_args()
    rng = random.Random(args.seed)
    genuine = stream(args.seconds, args.ppm, rng)
    damaged, flips = flipped(genuine, rng)
    figures: dict[str, Any] = {
        "seconds": args.seconds,
        "seed": args.seed,
        "ppm": args.ppm,
        "packets": len(genuine),
        "flips": len(flips),
        "before_revision": args.before,
    }
    for name, cls in (
        ("before", filter_at(args.before)),
        ("after", plausibility.PlausibilityFilter),
    ):
        figures[name] = measure(cls, genuine, damaged, flips, args.repeat)
    b, a = figures["before"], figures["after"]
    figures["check_us_ratio"] = round(a["check_us"] / b["check_us"], 3)
    print(json.dumps(figures, indent=2))

    def pair(key: str) -> str:
        return f"{b[key][0]}/{b[key][1]} → {a[key][0]}/{a[key][1]}"

    rows = [
        ("stream", f"{len(genuine)} packets, {args.seconds:g} s, {args.ppm:g} ppm", ""),
        (
            "genuine refused, before → after",
            f"{b['genuine_refused']} → {a['genuine_refused']}",
            "0",
        ),
        ("  by check, after", str(a["genuine_refused_by"]), ""),
        ("timer flips bit ≥ 5 caught", pair("flips_caught_bit5plus"), "all"),
        ("timer flips bit 0-4 caught", pair("flips_caught_bit0to4"), "(within slack)"),
        ("genuine successors refused", pair("successors_refused"), "0"),
        (
            "check() µs/packet",
            f"{b['check_us']} → {a['check_us']} ({figures['check_us_ratio']}×)",
            "",
        ),
    ]
    print()
    print(figure_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
