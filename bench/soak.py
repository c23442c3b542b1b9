"""Soak: ``idcmmd run`` against the emulated arm at line rate while faults strike at random.

The daemon runs as a child process (so a crash is an exit, and its resident
memory is its own); the emulator runs here, on a pseudo-terminal behind a
stable symlink, and journals every packet it writes with the counts, buttons
and device timer it put on the wire and the continuous joint angles they came
from. A Zenoh subscriber here receives every published tip. Faults, one at a
time at random moments (seeded): cable pulled (pty closed, reopened later
behind the same link), arm power-cycled, a burst of garbage bytes, an episode
of dropped bytes, an episode of corrupted bytes (one bit flipped), a stall.

Figures (JSON, then a table):

* ``crashes``: the daemon exited, or wrote a traceback (target 0);
* ``recovery_s``: per fault, from the arm's return (replug, power-up, end of
  the stall or byte episode, the burst) to the first tip published after it
  (target: each ≤ 1 s);
* ``wrong``: published tips whose (counts, buttons, timer) match no packet the
  emulator sent in the second before, or whose ``tip_mm`` disagrees with the
  model applied to those counts by more than the 4-decimal formatting; each is
  described against the packet nearest to it (count differences, error in mm,
  the fault it fell in) and sorted into ``wrong_detectable`` (the daemon's
  plausibility checks must have refused it: target 0) and
  ``wrong_undetectable`` (HCI has no checksum: damage within the checks'
  limits, or next to a packet the daemon refused or lost, whose bytes the soak
  cannot see); ``spike_filter`` says what a filter with one packet of
  look-ahead would have done with the published stream;
* ``implausible``: the packets the daemon refused, by check, from its status;
* ``truth_max_mm``: the largest distance between a matched tip and the model
  applied to the *continuous* joints (the encoder's quantisation, not a fault);
* ``delivered_fraction``: published over sent, for packets sent while the
  line was plugged, no fault active and the daemon streaming (from the first
  publication after each fault's end), target ≥ 0.99;
* ``rss_start_mb`` / ``rss_end_mb``: the daemon's resident memory after a
  warm-up and at the end (growth target < 5 MB).

Run from the repository root: ``python bench/soak.py [--seconds 600] [--seed 1] [--raw]``
(``--raw``: the daemon runs with ``[stream] plausibility = false``, for a before/after).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import random
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from _common import figure_table

RECOVERY_TARGET_S = 1.0
DELIVERED_TARGET = 0.99
RSS_GROWTH_TARGET_MB = 5.0
#: A published tip must match a packet written at most this long before it arrived.
MATCH_WINDOW_S = 1.0
#: Journal records older than this (behind the newest publication) are settled and counted.
SETTLE_S = 5.0
#: Packets written this soon after a fault's end still count as disturbed.
MARGIN_S = 0.05
#: How long a fault may take to recover before the soak calls it a failure.
GIVE_UP_S = 15.0
TIP_TOLERANCE_MM = 2e-4  # the tip is published with 4 decimals
#: A jump no hand gives an arm in one packet (1.4 ms): ≥ 8 counts is ≥ 0.18° (≥ 0.7° on joints 4-5).
SPIKE_COUNTS = 8
SUPPORTED_BUTTONS = 0x03
#: Neighbours farther apart than this (a gap in the stream) leave the middle tip undecided.
SPIKE_GAP_S = 0.02
#: A timer is called detectably ahead only by this much more than the daemon's slack
#: (the soak sees write and arrival times, not the daemon's read times).
TIMER_CLEAR_S = 0.01
WIRE_S = 16 * 10 / 115200  # one 0x23 packet at 115200 baud


@dataclass
class Episode:
    """One fault: when it struck, when the arm was back, the first tip after that."""

    kind: str
    start: float
    back: float | None = None
    detail: dict[str, Any] = field(default_factory=dict)
    first_tip: float | None = None

    @property
    def recovery_s(self) -> float | None:
        if self.back is None or self.first_tip is None:
            return None
        return self.first_tip - self.back


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _zenoh_config(connect: str) -> Any:
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    retry = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}
    conf.insert_json5("connect/retry", json.dumps(retry))
    return conf


class Checker:
    """Matches published tips against the emulator's journal as they arrive.

    The journal is appended on the emulator's thread; :meth:`process` runs on
    the soak's own thread and settles records older than ``SETTLE_S``, so
    memory stays bounded however long the soak runs.
    """

    def __init__(self, model: Any, counts_per_rev: tuple[int, ...]) -> None:
        self.model = model
        self.cpr = counts_per_rev
        self.journal: collections.deque[tuple[float, tuple[int, ...], int, int, tuple]] = (
            collections.deque()
        )
        self.inbox: collections.deque[tuple[float, bytes]] = collections.deque()
        self._pending: collections.deque[list[Any]] = collections.deque()  # [rec, delivered]
        self._index: dict[tuple, list[Any]] = {}
        self.episodes: list[Episode] = []
        self.published = 0
        self.matched = 0
        self.duplicates = 0
        self.duplicates_during: collections.Counter[str] = collections.Counter()
        self.wrong: list[dict[str, Any]] = []
        self.truth_max_mm = 0.0
        self.counted_sent = 0
        self.counted_delivered = 0
        self.first_tip_t: float | None = None
        self._recent: collections.deque[list[Any]] = collections.deque(maxlen=4096)
        self._cursor = 0
        self._window: collections.deque[tuple[float, tuple[int, ...], Any]] = collections.deque(
            maxlen=3
        )
        self.filter: collections.Counter[str] = collections.Counter()
        self._prev: tuple[Any, Any, float] | None = None  # last tip: (msg, record or None, t)
        self._prev2: tuple[Any, Any, float] | None = None  # the tip before it
        self.status: dict[str, Any] = {}

    # ----------------------------------------------------------------- threads
    def on_packet(self, record: Any) -> None:
        """The emulator's journal (its own thread)."""
        d = record.data
        timer = (d[2] << 7) | d[3]
        self.journal.append(
            (record.t_written, record.counts[:5], record.buttons, timer, record.joint_deg)
        )

    def on_status(self, sample: Any) -> None:
        """Zenoh's thread: the daemon's latest status (the implausible counts)."""
        self.status = json.loads(sample.payload.to_bytes())

    def on_sample(self, sample: Any) -> None:
        """Zenoh's thread: keep the bytes, parse later."""
        self.inbox.append((time.monotonic(), sample.payload.to_bytes()))

    # -------------------------------------------------------------- soak thread
    def process(self, now: float) -> None:
        journal, pending, index = self.journal, self._pending, self._index
        inbox = self.inbox
        arrived = len(inbox)  # first: every packet of these tips is in the journal by now
        while journal:
            rec = journal.popleft()
            entry = [rec, False]
            pending.append(entry)
            self._recent.append(entry)
            index.setdefault((rec[1], rec[2], rec[3]), []).append(entry)
        for _ in range(arrived):
            t_arrival, payload = inbox.popleft()
            self._check(t_arrival, json.loads(payload))
        open_starts = [e.start for e in self.episodes if e.first_tip is None]
        horizon = min([now - SETTLE_S, *open_starts])
        while pending and pending[0][0][0] < horizon:
            entry = pending.popleft()
            rec, delivered = entry
            key = (rec[1], rec[2], rec[3])
            same = index[key]
            same.remove(entry)
            if not same:
                del index[key]
            if self._counted(rec[0]):
                self.counted_sent += 1
                self.counted_delivered += delivered

    def _counted(self, t: float) -> bool:
        """Was a packet written at ``t`` sent while nothing disturbed the line?

        Records settle in time order and episodes follow one another, so one
        cursor walks the episodes once over the whole soak.
        """
        if self.first_tip_t is None or t < self.first_tip_t:
            return False
        eps = self.episodes
        while self._cursor < len(eps) and _end(eps[self._cursor]) < t:
            self._cursor += 1
        return not any(
            e.start - MARGIN_S <= t <= _end(e) for e in eps[self._cursor : self._cursor + 2]
        )

    def _counts(self, joint_deg: list[float]) -> tuple[int, ...]:
        return tuple(round(j * c / 360.0) for j, c in zip(joint_deg, self.cpr, strict=True))

    def _check(self, t_arrival: float, msg: dict[str, Any]) -> None:
        self.published += 1
        if self.first_tip_t is None:
            self.first_tip_t = t_arrival
        counts = self._counts(msg["joint_deg"])
        wrong_before = len(self.wrong)
        rec = self._match(t_arrival, msg, counts)
        self._spike_filter(
            t_arrival, counts, self.wrong[-1] if len(self.wrong) > wrong_before else None
        )
        if rec is not False:  # not a duplicate
            self._prev2, self._prev = self._prev, (msg, rec, t_arrival)

    def _spike_filter(
        self, t: float, counts: tuple[int, ...], wrong: dict[str, Any] | None
    ) -> None:
        """What a filter with one packet of look-ahead would do with the published stream.

        The middle of three consecutive tips (no more than ``SPIKE_GAP_S`` apart) is
        refused when some joint stands ``SPIKE_COUNTS`` or more from both neighbours
        while the neighbours agree within that: a single corrupted packet, since no
        hand moves an arm that far and back in two packet times.
        """
        w = self._window
        w.append((t, counts, wrong))
        if len(w) < 3:
            return
        (ta, a, _), (_, m, m_wrong), (tb, b, _) = w
        if tb - ta > SPIKE_GAP_S:
            if m_wrong is not None:
                self.filter["undecided"] += 1
                m_wrong["spike"] = None
            return
        spike = min(_jump(a, m), _jump(m, b)) >= SPIKE_COUNTS and _jump(a, b) < SPIKE_COUNTS
        if m_wrong is not None:
            m_wrong["spike"] = spike
            self.filter["refused_wrong" if spike else "passed_wrong"] += 1
        elif spike:
            self.filter["refused_good"] += 1
            # next to no fault: real motion taken for a spike (a false alarm proper)
            self.filter["refused_good_undisturbed"] += self._during(t) is None

    def _match(self, t_arrival: float, msg: dict[str, Any], counts: tuple[int, ...]) -> Any:
        """The record a right tip came from; None for a wrong tip, False for a duplicate."""
        key = (counts, msg["buttons"], msg["t_device"])
        # the same counts, buttons and timer tick can repeat (an arm at rest, 900 Hz timer):
        # take the oldest such packet not yet published
        same = [e for e in self._index.get(key, ()) if 0.0 <= t_arrival - e[0][0] <= MATCH_WINDOW_S]
        if not same:
            self._wrong(t_arrival, msg, counts, "no packet with these counts, buttons and timer")
            return None
        entry = next((e for e in same if not e[1]), None)
        if entry is None:
            self.duplicates += 1
            self.duplicates_during[str(self._during(t_arrival))] += 1
            return False
        entry[1] = True
        self.matched += 1
        rec = entry[0]
        for e in self.episodes[-2:]:  # recovered: a tip from a packet written after the return
            if e.first_tip is None and e.back is not None and rec[0] >= e.back:
                e.first_tip = t_arrival
        sent = [c * 360.0 / n for c, n in zip(counts, self.cpr, strict=True)]
        exact, _ = self.model.tip_and_axis_one(sent)
        err = _dist(exact, msg["tip_mm"])
        if err > TIP_TOLERANCE_MM:
            self._wrong(t_arrival, msg, counts, f"tip differs from the model by {err:.4f} mm")
            return None
        truth, _ = self.model.tip_and_axis_one(rec[4])
        self.truth_max_mm = max(self.truth_max_mm, _dist(truth, msg["tip_mm"]))
        return rec

    def _during(self, t: float) -> str | None:
        """The kind of fault disturbing the line at ``t``, if any."""
        return next(
            (e.kind for e in reversed(self.episodes) if e.start - MARGIN_S <= t <= _end(e)), None
        )

    def _wrong(self, t: float, msg: dict[str, Any], counts: tuple[int, ...], why: str) -> None:
        """A publication that matches nothing sent: describe it against the nearest packet.

        Nearest: differing in the fewest fields (counts, buttons, timer), then by
        the smallest count differences.
        """
        best = None
        recent = self._recent
        for i in range(len(recent) - 1, -1, -1):
            rec = recent[i][0]
            if rec[0] > t:
                continue
            if t - rec[0] > MATCH_WINDOW_S:
                break
            diffs = [
                min((a - b) % 16384, (b - a) % 16384) for a, b in zip(rec[1], counts, strict=True)
            ]
            buttons, timer = rec[2] != msg["buttons"], rec[3] != msg["t_device"]
            # a damaged packet differs from its own in few fields; neighbours differ in
            # the timer and in every moving joint as well
            fields = sum(d != 0 for d in diffs) + buttons + timer
            score = (fields, sum(diffs), buttons, timer)
            if best is None or score < best[0]:
                best = (score, rec, recent[i - 1][0] if i > 0 else None)
        info: dict[str, Any] = {"t": round(t, 3), "why": why, "joint_deg": msg["joint_deg"]}
        if best is not None:
            rec = best[1]
            truth, _ = self.model.tip_and_axis_one(rec[4])
            info.update(
                nearest_counts=list(rec[1]),
                published_counts=list(counts),
                count_diff=[
                    (c - r + 8192) % 16384 - 8192 for c, r in zip(counts, rec[1], strict=True)
                ],
                buttons=(msg["buttons"], rec[2]),
                timer=(msg["t_device"], rec[3]),
                error_mm=round(_dist(truth, msg["tip_mm"]), 4),
            )
            info["detectable_by"], info["context"] = self._detectable(t, msg, counts, rec, best[2])
        else:
            info["detectable_by"], info["context"] = None, "no packet near it"
        info["during"] = self._during(t)
        self.wrong.append(info)

    def _detectable(
        self, t: float, msg: dict[str, Any], counts: tuple[int, ...], rec: Any, before: Any
    ) -> tuple[str | None, str]:
        """Which plausibility check must have refused this tip, and the context it saw.

        The daemon's spike check compares a packet with the one it received just
        before. Its timer check unwraps a timer from the earlier of the two
        packets it accepted last, and refuses one later than the earliest
        arrival the recent accepted packets allow, by more than the slack, or
        later than the next packet of the same read (the look-ahead). The soak
        sees write and arrival times, not the daemon's reads, so it judges
        against the packet before, which it knows only when that was published
        right (the tip before this one came from the packet sent just before
        this one's). Then this tip is *detectable* when, against that packet,
        it shows a button the arm lacks; a timer ahead by clearly more than the
        slack of the clock (the longer of the gap between the two packets'
        writes and the one between the two tips' arrivals, which a late read
        stretches); a timer gone back behind that packet and the tip published
        before it, right too (the daemon reads it ~18 s ahead; one behind the
        packet before only, as a flip of timer bits 0-4 can put it, looks like
        a late packet); or a joint moved beyond the fastest hand in the time the
        packets' timers say passed (the driver's limit, worked out here from its
        constants). One timer flip this calls detectable and the daemon cannot
        see: forward, on the last packet of a late read (no successor in the
        read for the look-ahead, the earliest arrival raised by the lateness).
        Otherwise the daemon's reference was a packet it refused or lost
        (damaged too, perhaps the same way), which no check without a checksum
        can see past.
        """
        from idcmm.driver.plausibility import (
            MAX_JOINT_SPEED_DPS,
            SPIKE_MARGIN_COUNTS,
            TIMER_SLACK_S,
            TIMER_TICK_S,
        )

        if msg["buttons"] & ~SUPPORTED_BUTTONS:
            return "buttons", "any"
        prev = self._prev
        if prev is None or prev[1] is None or before is None or prev[1] is not before:
            return None, "after a refused or lost packet"
        pmsg = prev[0]
        ticks = _ticks(pmsg["t_device"], msg["t_device"])
        clock = max(rec[0] - before[0], t - prev[2])
        if ticks < 0:
            p2 = self._prev2
            if (
                p2 is not None
                and p2[1] is not None
                and _ticks(p2[0]["t_device"], msg["t_device"]) < 0
            ):
                return "timer", "after a right tip"  # behind both: unwrapped ~18 s ahead
        elif ticks * TIMER_TICK_S > clock + TIMER_SLACK_S + TIMER_CLEAR_S:
            return "timer", "after a right tip"
        dt = max(WIRE_S, ticks * TIMER_TICK_S)
        prev_counts = self._counts(pmsg["joint_deg"])
        for c, p, cpr in zip(counts, prev_counts, self.cpr, strict=True):
            limit = MAX_JOINT_SPEED_DPS / 360.0 * cpr * dt + SPIKE_MARGIN_COUNTS
            if min((c - p) % cpr, (p - c) % cpr) > limit:  # published angles: counts mod cpr
                return "spike", "after a right tip"
        return None, "within the limits after a right tip"


def _ticks(before: int, after: int) -> int:
    """How far the 14-bit timer went from ``before`` to ``after``, in ticks (-8192…8191)."""
    return (after - before + 8192) % 16384 - 8192


def _jump(a: tuple[int, ...], b: tuple[int, ...]) -> int:
    """The largest change of one joint between two count vectors (14-bit wrap-around)."""
    return max(min((x - y) % 16384, (y - x) % 16384) for x, y in zip(a, b, strict=True))


def _end(e: Episode) -> float:
    """Until when an episode disturbs the line: its first tip, at least ``MARGIN_S`` after."""
    end = e.first_tip if e.first_tip is not None else float("inf")
    return end if e.back is None else max(end, e.back + MARGIN_S)


def _dist(a: Any, b: Any) -> float:
    return sum((x - y) ** 2 for x, y in zip(a, b, strict=True)) ** 0.5


def _inject(emu: Any, fault: Any, rng: random.Random, checker: Checker, stop: float) -> Episode:
    """Strike one fault (a ``Fault``); returns when the arm is back (its ``back`` time set)."""
    from idcmm.driver.emulator import Fault

    f = emu.faults
    now = time.monotonic()
    ep = Episode(fault.value, now)
    checker.episodes.append(ep)

    def hold(seconds: float) -> None:
        end = min(time.monotonic() + seconds, stop)
        while time.monotonic() < end:
            checker.process(time.monotonic())
            time.sleep(0.05)

    if fault is Fault.UNPLUG:
        ep.detail["off_s"] = off = round(rng.uniform(0.2, 3.0), 3)
        f.unplug()
        hold(off)
        f.replug()
    elif fault is Fault.POWER_CYCLE:
        f.power_cycle()
    elif fault is Fault.GARBAGE:
        ep.detail["bytes"] = n = rng.randint(1, 400)
        f.garbage(n)
    elif fault in (Fault.DROP, Fault.CORRUPT):
        ep.detail["rate"] = rate = round(10 ** rng.uniform(-3.0, -1.7), 5)
        ep.detail["for_s"] = length = round(rng.uniform(0.3, 2.0), 3)
        f.set_rate(fault, rate)
        hold(length)
        f.set_rate(fault, 0.0)
    elif fault is Fault.STALL:
        ep.detail["for_s"] = length = round(rng.uniform(0.1, 2.5), 3)
        f.stall(length)
        hold(length)
    ep.back = time.monotonic()
    return ep


def run_soak(
    seconds: float,
    *,
    seed: int = 1,
    gap_s: tuple[float, float] = (2.0, 6.0),
    kinds: tuple[str, ...] | None = None,
    workdir: Path | None = None,
    log=None,
    plausibility: bool = True,
) -> dict[str, Any]:
    """Run the soak for ``seconds``; returns the figures (see the module docstring)."""
    from idcmm.calibration.presets import load_preset
    from idcmm.daemon.emulated import build_emulator
    from idcmm.driver.emulator import DEFAULT_COUNTS_PER_REV, Fault

    schedule = list(Fault) if kinds is None else [Fault(k) for k in kinds]
    rng = random.Random(seed)
    tmp = tempfile.TemporaryDirectory(prefix="idcmm-soak-") if workdir is None else None
    folder = Path(tmp.name) if tmp is not None else workdir
    assert folder is not None
    link = str(folder / "arm")
    settings = folder / "idcmmd.toml"
    settings.write_text(
        "# the soak runs on the defaults\n"
        if plausibility
        else "[stream]\nplausibility = false  # raw packets: the before of a before/after\n",
        encoding="utf-8",
    )
    checker = Checker(load_preset("paper-true"), DEFAULT_COUNTS_PER_REV)
    emu = build_emulator("paper", seed=seed, baudrate=115200)
    emu.journal = checker.on_packet
    emu.serve_pty(link)
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("NOTIFY_SOCKET", None)
    err_path = folder / "daemon.stderr"
    err_file = err_path.open("w")
    child = subprocess.Popen(
        [
            *(sys.executable, "-m", "idcmm.daemon", "run", "--config", str(settings)),
            *("--port", link, "--calibration", "preset:paper-true", "--arm", "soak"),
            *("--listen", ep, "--no-scouting"),
        ],
        stdout=subprocess.DEVNULL,
        stderr=err_file,
        env=env,
    )
    import zenoh

    crashes = 0
    faults: collections.Counter[str] = collections.Counter()
    rss: dict[str, float] = {}
    session = zenoh.open(_zenoh_config(ep))
    sub = session.declare_subscriber("idcmm/soak/tip", checker.on_sample)
    status_sub = session.declare_subscriber("idcmm/soak/status", checker.on_status)
    try:
        deadline = time.monotonic() + 30.0
        while checker.first_tip_t is None:
            checker.process(time.monotonic())
            if child.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the daemon never published:\n{err_path.read_text()}")
            time.sleep(0.05)
        time.sleep(2.0)  # warm-up: imports done, buffers sized
        rss["start"] = _rss_mb(child.pid)
        rss["max"] = rss["start"]
        t0 = time.monotonic()
        stop = t0 + seconds
        next_fault = t0 + rng.uniform(*gap_s)
        while time.monotonic() < stop:
            now = time.monotonic()
            checker.process(now)
            if child.poll() is not None:
                crashes += 1
                break
            rss["max"] = max(rss["max"], _rss_mb(child.pid))
            if now >= next_fault:
                fault = rng.choice(schedule)
                kind = fault.value
                faults[kind] += 1
                episode = _inject(emu, fault, rng, checker, stop)
                # past the end too: the last fault's recovery counts like the others
                while episode.first_tip is None and time.monotonic() < episode.back + GIVE_UP_S:
                    checker.process(time.monotonic())
                    time.sleep(0.01)
                if log is not None:
                    r = episode.recovery_s
                    log(f"{now - t0:7.1f} s  {kind:<11} {episode.detail}  recovery {r}")
                next_fault = time.monotonic() + rng.uniform(*gap_s)
            time.sleep(0.05)
        wall = time.monotonic() - t0
        if child.poll() is None:
            rss["end"] = _rss_mb(child.pid)
        time.sleep(0.5)
        checker.process(time.monotonic() + SETTLE_S + 1.0)  # settle everything
    finally:
        sub.undeclare()
        status_sub.undeclare()
        session.close()
        if child.poll() is None:
            child.terminate()
            try:
                rc = child.wait(10)
            except subprocess.TimeoutExpired:
                child.kill()
                rc = child.wait()
                crashes += 1
        else:
            rc = child.returncode
        err_file.close()
        emu.stop()
    stderr = err_path.read_text(errors="replace")
    if rc != 0 or "Traceback" in stderr:
        crashes = max(crashes, 1)
    if tmp is not None:
        tmp.cleanup()
    recoveries = [e for e in checker.episodes if e.back is not None]
    times = [e.recovery_s for e in recoveries if e.recovery_s is not None]
    unrecovered = sum(e.recovery_s is None for e in recoveries)
    by_kind: dict[str, list[float]] = collections.defaultdict(list)
    for e in recoveries:
        if e.recovery_s is not None:
            by_kind[e.kind].append(e.recovery_s)
    delivered = checker.counted_delivered / checker.counted_sent if checker.counted_sent else 0.0
    figures: dict[str, Any] = {
        "seconds": round(wall, 1),
        "seed": seed,
        "daemon_exit_status": rc,
        "crashes": crashes,
        "emulator_failed": emu.exception is not None,
        "faults": dict(faults),
        "fault_count": sum(faults.values()),
        "unrecovered": unrecovered,
        "recovery_max_s": round(max(times), 3) if times else None,
        "recovery_median_s": round(sorted(times)[len(times) // 2], 3) if times else None,
        "recovery_over_target": sum(t > RECOVERY_TARGET_S for t in times),
        "recovery_max_by_kind_s": {k: round(max(v), 3) for k, v in sorted(by_kind.items())},
        "recovery_s": [[e.kind, round(e.recovery_s, 3)] for e in recoveries if e.recovery_s],
        "published": checker.published,
        "matched": checker.matched,
        "duplicates": checker.duplicates,
        "wrong": len(checker.wrong),
        "wrong_outside_corruption": sum(w["during"] != "corrupt" for w in checker.wrong),
        "wrong_outside_damage": sum(w["during"] not in ("corrupt", "drop") for w in checker.wrong),
        "wrong_by_fault": dict(collections.Counter(str(w["during"]) for w in checker.wrong)),
        "wrong_detectable": sum(bool(w.get("detectable_by")) for w in checker.wrong),
        "wrong_detectable_by": dict(
            collections.Counter(w["detectable_by"] for w in checker.wrong if w["detectable_by"])
        ),
        "wrong_detectable_examples": [w for w in checker.wrong if w["detectable_by"]][:20],
        "wrong_undetectable": sum(not w.get("detectable_by") for w in checker.wrong),
        "wrong_undetectable_by_context": dict(
            collections.Counter(w["context"] for w in checker.wrong if not w["detectable_by"])
        ),
        "wrong_undetectable_max_mm": max(
            (w.get("error_mm", 0.0) for w in checker.wrong if not w.get("detectable_by")),
            default=0.0,
        ),
        "plausibility": plausibility,
        "implausible": checker.status.get("implausible"),
        "implausible_by": checker.status.get("implausible_by"),
        "wrong_max_mm": max((w.get("error_mm", 0.0) for w in checker.wrong), default=0.0),
        "spike_filter": {
            k: checker.filter[k]
            for k in (
                "refused_wrong",
                "passed_wrong",
                "undecided",
                "refused_good",
                "refused_good_undisturbed",
            )
        },
        "spike_filter_passed_max_mm": _passed_max(checker),
        "wrong_examples": checker.wrong[:20],
        "wrong_outside_corruption_examples": [w for w in checker.wrong if w["during"] != "corrupt"][
            :50
        ],
        "duplicates_during": dict(checker.duplicates_during),
        "truth_max_mm": round(checker.truth_max_mm, 4),
        "counted_sent": checker.counted_sent,
        "counted_delivered": checker.counted_delivered,
        "delivered_fraction": round(delivered, 5),
        "rss_start_mb": round(rss.get("start", float("nan")), 2),
        "rss_end_mb": round(rss.get("end", float("nan")), 2),
        "rss_max_mb": round(rss.get("max", float("nan")), 2),
    }
    figures["rss_growth_mb"] = round(figures["rss_end_mb"] - figures["rss_start_mb"], 2)
    figures["targets_met"] = bool(
        crashes == 0
        and not figures["emulator_failed"]
        and unrecovered == 0
        and figures["recovery_over_target"] == 0
        and figures["wrong_detectable"] == 0
        and figures["wrong_outside_damage"] == 0
        and delivered >= DELIVERED_TARGET
        and figures["rss_growth_mb"] < RSS_GROWTH_TARGET_MB
    )
    return figures


def _passed_max(checker: Checker) -> float:
    """The largest error among wrong tips that the spike filter would not have refused."""
    return max(
        (w.get("error_mm", 0.0) for w in checker.wrong if w.get("spike") is False), default=0.0
    )


def table(f: dict[str, Any]) -> str:
    rows = [
        ("duration", f"{f['seconds']} s, seed {f['seed']}", ""),
        ("faults injected", f"{f['fault_count']} {f['faults']}", ""),
        ("crashes", f"{f['crashes']} (exit status {f['daemon_exit_status']})", "0"),
        (
            "recovery arm back → first tip",
            f"max {f['recovery_max_s']} s, median {f['recovery_median_s']} s, "
            f"{f['recovery_over_target']} over target, {f['unrecovered']} never",
            f"each ≤ {RECOVERY_TARGET_S} s",
        ),
        ("  max by fault", f"{f['recovery_max_by_kind_s']}", ""),
        ("tips published", f"{f['published']} ({f['duplicates']} duplicates)", ""),
        (
            "wrong tips published",
            f"{f['wrong']}, during {f['wrong_by_fault']}, max error {f['wrong_max_mm']} mm",
            "only from damaged bytes",
        ),
        (
            "  spike filter (1-packet look-ahead)",
            f"{f['spike_filter']}; passed ones err by ≤ {f['spike_filter_passed_max_mm']} mm",
            "",
        ),
        (
            "  detectable (a check must refuse)",
            f"{f['wrong_detectable']} {f['wrong_detectable_by']}",
            "0",
        ),
        (
            "  undetectable without a checksum",
            f"{f['wrong_undetectable']} {f['wrong_undetectable_by_context']}, "
            f"max error {f['wrong_undetectable_max_mm']} mm",
            "",
        ),
        (
            "refused as implausible",
            f"{f['implausible']} {f['implausible_by']} (plausibility {f['plausibility']})",
            "",
        ),
        ("tip vs continuous truth", f"max {f['truth_max_mm']} mm (encoder quantisation)", ""),
        (
            "delivered while connected",
            f"{f['counted_delivered']}/{f['counted_sent']} = {f['delivered_fraction']:.5f}",
            f"≥ {DELIVERED_TARGET}",
        ),
        (
            "daemon RSS",
            f"{f['rss_start_mb']} → {f['rss_end_mb']} MB (max {f['rss_max_mb']}), "
            f"growth {f['rss_growth_mb']} MB",
            f"< {RSS_GROWTH_TARGET_MB} MB",
        ),
    ]
    return figure_table(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=600.0, help="soak time (default 600)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the faults and the arm")
    parser.add_argument("--verbose", action="store_true", help="one line per fault on stderr")
    parser.add_argument(
        "--raw", action="store_true", help="run the daemon with [stream] plausibility = false"
    )
    args = parser.parse_args(argv)
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if args.verbose else None
    figures = run_soak(args.seconds, seed=args.seed, log=log, plausibility=not args.raw)
    print(json.dumps(figures, indent=2))
    print()
    print(table(figures))
    return 0 if figures["targets_met"] else 1


if __name__ == "__main__":
    sys.exit(main())
