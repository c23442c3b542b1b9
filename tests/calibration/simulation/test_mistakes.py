"""Planted mistakes: physical (the true tip moves by the mistake), removable record by record."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.files import read_calibration
from idcmm.calibration.session import read_session
from idcmm.calibration.simulation.experiment import simulate_preset
from idcmm.calibration.simulation.mistakes import (
    MistakeKind,
    choose_mistakes,
    displaced_readings,
    plant_mistakes,
    rewrite_session,
    without_mistakes,
)


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return simulate_preset(tmp_path_factory.mktemp("sim"), seed=3, design="guided", locations=12)


def test_displaced_readings_move_the_tip_and_keep_the_stylus(sim: dict[str, Path]) -> None:
    truth = read_calibration(sim["truth"])
    q = np.array([r.joint_deg for r in read_session(sim["train"]).insertions.values()])[:6]
    shift = np.random.default_rng(0).normal(0.0, 0.5, (6, 3))
    moved = displaced_readings(truth, q, shift)
    p0, z0 = truth.tip_and_axis(q)
    p1, z1 = truth.tip_and_axis(moved)
    np.testing.assert_allclose(p1 - p0, shift, atol=1e-7)
    np.testing.assert_allclose(z1, z0, atol=1e-9)


def test_planted_mistakes_are_where_they_say_and_removed_whole(
    sim: dict[str, Path], tmp_path: Path
) -> None:
    src = read_session(sim["train"])
    truth = read_calibration(sim["truth"])
    rng = np.random.default_rng(4)
    planted = choose_mistakes(src, truth, rng)
    bad = plant_mistakes(src, tmp_path / "bad.jsonl", truth, planted, rng)
    wrong = next(m for m in planted if m.kind is MistakeKind.WRONG_HOLE)
    # the wrong hole's tip sits in the pair's other hole: the two tips meet
    q = np.array([bad.insertions[(wrong.where, h)].joint_deg for h in (0, 1)])
    p, _ = truth.tip_and_axis(q)
    assert np.linalg.norm(p[0] - p[1]) < 1e-6 and 35.0 < wrong.shift_mm < 45.0
    for m in planted:
        if m.kind is MistakeKind.MIS_SEAT:  # the distance changes by the mis-seat, ±
            q = np.array([bad.insertions[(m.where, h)].joint_deg for h in (0, 1)])
            q_src = np.array([src.insertions[(m.where, h)].joint_deg for h in (0, 1)])
            d_bad = np.linalg.norm(np.subtract(*truth.tip_and_axis(q)[0]))
            d_src = np.linalg.norm(np.subtract(*truth.tip_and_axis(q_src)[0]))
            assert abs(d_bad - d_src) == pytest.approx(0.5, abs=1e-6)
    untouched = {(m.where, m.which) for m in planted if not m.is_articulation}
    for key, rec in src.insertions.items():
        if key not in untouched:
            assert bad.insertions[key].joint_deg == rec.joint_deg
    gone = without_mistakes(bad, tmp_path / "gone.jsonl", planted)
    pairs = {m.where for m in planted if not m.is_articulation}
    assert {loc for loc, _ in gone.insertions} == {loc for loc, _ in src.insertions} - pairs
    lifted = [(m.where, m.which) for m in planted if m.is_articulation]
    assert set(gone.spat) == set(src.spat) - set(lifted)


def test_rewrite_keeps_the_first_repeats_of_each_hole(sim: dict[str, Path], tmp_path: Path) -> None:
    src = read_session(sim["train"])
    four = rewrite_session(src, tmp_path / "four.jsonl", max_repeats=4)
    for hole in (0, 1):
        mine = [r.joint_deg for r in src.repeats if r.hole == hole]
        kept = [r.joint_deg for r in four.repeats if r.hole == hole]
        assert kept == mine[:4] and len(mine) > 4
    assert four.header.counts_per_rev == src.header.counts_per_rev
