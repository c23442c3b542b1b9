"""A short soak (``bench/soak.py`` for ~30 s with faults every 1-3 s) and the soak's own checker.

The full ten minutes is a benchmark (``python bench/soak.py``); here the same
code runs briefly, so a regression in recovery or in what gets published shows
up in the suite. The checker is tested first on a hand-made journal, so a
soak that reports nothing wrong is known to be able to report something.

Known limit: the HCI packet has no checksum. The daemon's plausibility checks
(framing, buttons, timer, joint speed) refuse damage they can see, and the
soak asserts that no wrong tip they must have refused is published; a flip
in the low bits of a count, within what a hand could move the joint in one
packet time, or damage next to a packet the daemon refused (its reference),
stays undetectable and is only measured. Faults other than damaged bytes must
publish nothing wrong at all.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from idcmm.calibration.presets import load_preset
from idcmm.daemon.messages import TipEncoder
from idcmm.driver import protocol as P
from idcmm.driver.emulator import DEFAULT_COUNTS_PER_REV, PacketRecord

ROOT = Path(__file__).resolve().parents[2]
# The bench scripts import their shared helpers (bench/_common.py) as a script would.
sys.path.insert(0, str(ROOT / "bench"))
_spec = importlib.util.spec_from_file_location("idcmm_bench_soak", ROOT / "bench" / "soak.py")
assert _spec is not None and _spec.loader is not None
soak = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = soak
_spec.loader.exec_module(soak)

MODEL = load_preset("paper-true")
CPR = DEFAULT_COUNTS_PER_REV


class _Sample:
    """What Zenoh hands a subscriber callback: only ``payload.to_bytes()`` is used."""

    def __init__(self, data: bytes) -> None:
        self.payload = self
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


def _record(t: float, counts: tuple[int, ...], timer: int) -> PacketRecord:
    data = P.build_packet(0x23, 0, [*counts, 8416], timer=timer)
    joint = tuple(c * 360.0 / n + 0.001 for c, n in zip(counts, CPR, strict=True))
    return PacketRecord(t, (*counts, 8416), joint, 0, data)


def _tip(counts: tuple[int, ...], timer: int, *, seq: int = 1, buttons: int = 0) -> bytes:
    joint = tuple(c * 360.0 / n for c, n in zip(counts, CPR, strict=True))
    tip, axis = MODEL.tip_and_axis_one(joint)
    return TipEncoder(MODEL.digest()).encode(seq, 0, timer, tip, axis, joint, buttons)


def test_checker_tells_sent_from_corrupted_and_counts_deliveries():
    checker = soak.Checker(MODEL, CPR)
    base = (1071, 2333, 7612, 510, 1868)
    for i in range(6):  # six packets 1.4 ms apart, moving one count a packet on joint 1
        counts = (base[0] + i, *base[1:])
        checker.on_packet(_record(100.0 + 0.0014 * i, counts, 600 + i))
    checker.inbox.append((100.001, _tip(base, 600)))  # sent: matches
    checker.inbox.append((100.003, _tip((base[0] + 1, *base[1:]), 601)))  # sent: matches
    wrong = (base[0] + 2 + 64, *base[1:])  # bit 6 of the low byte flipped in transit
    checker.inbox.append((100.004, _tip(wrong, 602)))
    checker.inbox.append((100.005, _tip((base[0] + 3, *base[1:]), 603)))
    checker.inbox.append((100.006, _tip((base[0] + 3, *base[1:]), 603)))  # published twice
    moved = json.loads(_tip((base[0] + 4, *base[1:]), 604))
    moved["tip_mm"][0] += 0.01  # right counts, wrong kinematics
    checker.inbox.append((100.007, json.dumps(moved).encode()))
    checker.process(100.01)
    assert (checker.published, checker.matched, checker.duplicates) == (6, 4, 1)
    assert len(checker.wrong) == 2
    flip, kin = checker.wrong
    assert flip["count_diff"] == [64, 0, 0, 0, 0] and flip["detectable_by"] == "spike"
    assert flip["context"] == "after a right tip"
    assert "differs from the model by 0.0100 mm" in kin["why"]
    assert checker.filter["refused_wrong"] == 1 and checker.filter["refused_good"] == 0
    # the quantisation (0.001° on every joint) is seen and stays small
    assert 0.0 < checker.truth_max_mm < 0.05
    # settle: the first packet precedes the first tip (start-up, not counted); of the five
    # after it, 601, 603 and 604 arrived (604 with a wrong tip, counted above), 602 arrived
    # corrupted and 605 never
    checker.process(200.0)
    assert (checker.counted_sent, checker.counted_delivered) == (5, 3)


def test_checker_sorts_wrong_tips_into_detectable_and_not():
    """By hand: 720°/s for one packet time is 45.5 counts on joint 1 (16384/rev), + 1."""
    checker = soak.Checker(MODEL, CPR)
    base = (1071, 2333, 7612, 510, 1868)
    for i in range(8):  # 1.4 ms apart, one count a packet on joint 1, one tick a packet
        checker.on_packet(_record(100.0 + 0.0014 * i, (base[0] + i, *base[1:]), 600 + i))

    def at(i: int, extra: int = 0, timer: int = 0, buttons: int = 0) -> None:
        counts = (base[0] + i + extra, *base[1:])
        tip = _tip(counts, 600 + i + timer, buttons=buttons)
        checker.inbox.append((100.0015 + 0.0014 * i, tip))

    at(0)
    at(1, extra=16)  # 17 counts from the right tip before: within the limit
    at(3, extra=64)  # 602 never published: the daemon's reference is unknown
    at(4)
    at(5, extra=48)  # 49 > 46.5 after a right tip: a spike the daemon must refuse
    at(6)
    at(7, timer=40)  # 41 ticks = 46 ms after a tip 1.4 ms before: > 20 ms slack + 10 ms
    checker.process(100.1)
    kinds = [(w["detectable_by"], w["context"]) for w in checker.wrong]
    assert kinds == [
        (None, "within the limits after a right tip"),
        (None, "after a refused or lost packet"),
        ("spike", "after a right tip"),
        ("timer", "after a right tip"),
    ]
    checker = soak.Checker(MODEL, CPR)
    checker.on_packet(_record(100.0, base, 600))
    checker.inbox.append((100.001, _tip(base, 600, buttons=0x10)))  # no such pedal
    checker.process(100.1)
    assert [w["detectable_by"] for w in checker.wrong] == ["buttons"]


def test_checker_calls_a_timer_gone_back_detectable_only_behind_both_tips_before():
    """The daemon unwraps a timer from the earlier of the two packets it accepted last: one
    behind both reads as ~18 s ahead and is refused; one behind the last only looks like a
    late packet (a flip of timer bits 0-4 is jitter). Seed 3's 60 s soak published such a
    tip (sent 5774, flipped to 5772 after 5773) and the checker called it detectable."""
    checker = soak.Checker(MODEL, CPR)
    base = (1071, 2333, 7612, 510, 1868)
    for i in range(8):  # 1.4 ms apart, one count a packet on joint 1, one tick a packet
        checker.on_packet(_record(100.0 + 0.0014 * i, (base[0] + i, *base[1:]), 600 + i))

    def at(i: int, timer: int = 0) -> None:
        tip = _tip((base[0] + i, *base[1:]), 600 + i + timer)
        checker.inbox.append((100.0015 + 0.0014 * i, tip))

    at(0)
    at(1)
    at(2)
    at(3, timer=-2)  # 601: behind 602, not behind 601: accepted as a late packet would be
    at(4)
    at(5)
    at(6, timer=-3)  # 603: behind 604 and 605, unwrapped ~18 s ahead: the daemon refuses it
    checker.process(100.1)
    kinds = [(w["timer"], w["detectable_by"], w["context"]) for w in checker.wrong]
    assert kinds == [
        ((601, 603), None, "within the limits after a right tip"),
        ((603, 606), "timer", "after a right tip"),
    ]


def test_checker_excludes_disturbed_packets_from_the_delivered_fraction():
    checker = soak.Checker(MODEL, CPR)
    base = (1071, 2333, 7612, 510, 1868)
    checker.on_packet(_record(10.0, base, 1))
    checker.inbox.append((10.001, _tip(base, 1)))  # the first tip: counting starts after it
    checker.on_packet(_record(10.5, base, 3))
    checker.inbox.append((10.501, _tip(base, 3)))  # undisturbed and published: counted
    checker.process(10.6)
    checker.episodes.append(soak.Episode("unplug", 11.0, back=12.0))
    checker.on_packet(_record(11.5, base, 5))  # while unplugged: never published, not counted
    checker.on_packet(_record(12.5, base, 9))
    checker.inbox.append((12.501, _tip(base, 9)))  # the recovery: not counted
    checker.on_packet(_record(13.0, base, 13))  # after the recovery, lost: counted
    checker.process(12.6)
    assert checker.episodes[0].recovery_s == pytest.approx(0.501)
    checker.process(100.0)
    assert (checker.counted_sent, checker.counted_delivered) == (2, 1)


@pytest.mark.slow
def test_short_soak_with_every_fault(tmp_path: Path):
    lines: list[str] = []
    f = soak.run_soak(30.0, seed=7, gap_s=(1.0, 3.0), workdir=tmp_path, log=lines.append)
    report = json.dumps({k: v for k, v in f.items() if k != "wrong_examples"}, indent=1)
    report += "\n" + "\n".join(lines)
    assert f["crashes"] == 0 and not f["emulator_failed"], report
    assert f["fault_count"] >= 8, report
    assert f["unrecovered"] == 0, report
    # the bench holds each recovery to 2 s; a shared, loaded test machine gets 50 % more
    assert f["recovery_max_s"] < 1.5 * soak.RECOVERY_TARGET_S, report
    # a cable pulled, a power cycle, garbage or a stall never publish a wrong tip; damaged
    # bytes can, but only damage no check can see without a checksum
    assert set(f["wrong_by_fault"]) <= {"corrupt", "drop"}, report
    assert f["wrong_detectable"] == 0, report
    assert f["wrong_detectable"] + f["wrong_undetectable"] == f["wrong"], report
    assert isinstance(f["implausible"], int), report  # the daemon's status carries the count
    assert f["faults"].get("corrupt", 0) == 0 or f["implausible"] > 0, report
    assert f["spike_filter"]["refused_good_undisturbed"] == 0, report  # motion is no spike
    assert f["published"] > 10_000, report
    assert f["delivered_fraction"] >= soak.DELIVERED_TARGET, report
    assert f["rss_growth_mb"] < soak.RSS_GROWTH_TARGET_MB, report
