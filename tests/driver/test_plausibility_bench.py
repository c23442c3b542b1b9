"""The filter on the plausibility bench's synthetic streams (``bench/plausibility.py``), new seeds.

The bench's default seed is the one its documented figures come from; these
run seeds it was not looked at with, and check what must hold whatever the
draw: no genuine packet refused (late reads, device pauses, drift), no
genuine successor of a flipped packet refused, and the flips of bit 5 or
above caught except where a late read hides them (a few in a hundred).
"""

from __future__ import annotations

import random
import runpy
import sys
from pathlib import Path

import pytest

from idcmm.driver.plausibility import PlausibilityFilter

BENCH = Path(__file__).resolve().parents[2] / "bench"
sys.path.insert(0, str(BENCH))  # the bench imports its helpers as a script would
bench = runpy.run_path(str(BENCH / "plausibility.py"), run_name="idcmm_bench_plausibility")


def test_the_synthetic_stream_is_read_in_order_and_late_only() -> None:
    packets = bench["stream"](20.0, 100.0, random.Random(11))
    reads = [t for _, _, t in packets]
    assert reads == sorted(reads)
    # at 720/s the sends are 1/720 s apart plus pauses, so no read is before its send
    assert all(t >= 100.0 + k / 720 for k, t in enumerate(reads))
    assert reads[-1] - reads[0] > 20.0 - 0.2  # device pauses only make it longer


@pytest.mark.parametrize("seed", [12, 13])
def test_late_reads_and_pauses_cost_no_genuine_packet(seed: int) -> None:
    rng = random.Random(seed)
    genuine = bench["stream"](20.0, -150.0 if seed % 2 else 150.0, rng)
    damaged, flips = bench["flipped"](genuine, rng)
    f = bench["measure"](PlausibilityFilter, genuine, damaged, flips, repeat=1)
    assert f["genuine_refused"] == 0
    assert f["successors_refused"][0] == 0 and f["successors_refused"][1] > 30
    caught, high = f["flips_caught_bit5plus"]
    assert high > 20 and caught >= 0.95 * high
