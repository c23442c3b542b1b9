"""Still-window averaging on pedal presses."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest

from idcmm.calibration.collect import (
    Collector,
    NotStillError,
    StillnessRule,
    TooFewSamplesError,
)


@dataclass(frozen=True)
class R:
    t: float
    joint_deg: tuple[float, ...]
    buttons: int = 0


def stream(
    n: int,
    rate: float = 500.0,
    *,
    press_at: int | None = None,
    drift: float = 0.0,
    pedal_bit: int = 0,
    start: float = 10.0,
):
    out = []
    for k in range(n):
        jitter = 0.001 * math.sin(1.7 * k)  # deterministic small jitter
        q = (10.0 + jitter, 20.0 + drift * k, 30.0, 40.0 - jitter, 50.0)
        buttons = (1 << pedal_bit) if press_at is not None and k >= press_at else 0
        out.append(R(start + k / rate, q, buttons))
    return out


def test_press_averages_the_window_before_it():
    rule = StillnessRule(window_s=0.1, max_spread_deg=0.01, min_samples=10)
    got = [x for x in Collector(rule).insertions(stream(300, press_at=200))]
    assert len(got) == 1
    ins = got[0]
    # The window [t_press - 0.1, t_press] at 500 Hz holds 51 readings (both ends).
    assert ins.samples == 51 and ins.pedal == 0
    window = stream(300, press_at=200)[150:201]
    mean0 = math.fsum(r.joint_deg[0] for r in window) / 51
    assert ins.joint_deg[0] == pytest.approx(mean0, abs=1e-12)
    assert ins.joint_deg[2] == 30.0 and ins.joint_std_deg[2] == 0.0
    expected_std = math.sqrt(math.fsum((r.joint_deg[0] - mean0) ** 2 for r in window) / 50)
    assert ins.joint_std_deg[0] == pytest.approx(expected_std, rel=1e-9)


def test_holding_the_pedal_gives_one_insertion_and_release_none():
    readings = stream(300, press_at=200)
    readings += [R(r.t + 1.0, r.joint_deg, 0) for r in stream(50)]
    got = list(Collector().insertions(readings))
    assert len(got) == 1


def test_a_moving_arm_is_refused_with_the_joint_named():
    rule = StillnessRule(window_s=0.1, max_spread_deg=0.05)
    got = list(Collector(rule).insertions(stream(300, press_at=200, drift=0.01)))
    assert len(got) == 1 and isinstance(got[0], NotStillError)
    assert got[0].joint == 1 and got[0].spread_deg == pytest.approx(0.5, rel=0.03)
    assert "hold still: joint 2" in str(got[0])


def test_too_few_samples_is_its_own_error():
    got = list(Collector(StillnessRule(min_samples=10)).insertions(stream(5, press_at=4)))
    assert isinstance(got[0], TooFewSamplesError)


def test_the_other_pedal_is_reported_by_its_bit():
    got = list(Collector().insertions(stream(300, press_at=250, pedal_bit=1)))
    assert got[0].pedal == 1


def test_history_is_bounded():
    c = Collector(StillnessRule(window_s=0.1), history_s=0.5)
    for r in stream(5000):
        c.feed(r)
    assert len(c._buf) <= 0.5 * 500 + 2
