"""The honest-uncertainty bench's own arithmetic (``bench/uncertainty.py``): its true errors.

A calibration that is the true arm itself, but for the base frame's
convention (``d1``, ``e1`` at the nominal's, as every solve holds them), has
no error beyond the readings' rounding: the bench must find none, whatever
the turn ``Δe1`` between the two frames.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from idcmm.calibration.ik import readings_from_gamma
from idcmm.calibration.model import PARAMETER_NAMES, KinematicModel
from idcmm.calibration.presets import load_preset
from idcmm.calibration.simulation.virtual_arm import VirtualArm
from idcmm.calibration.solver.noise import NoiseModel
from idcmm.calibration.uncertainty import CalibrationCovariance

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
_spec = importlib.util.spec_from_file_location(
    "idcmm_bench_uncertainty", ROOT / "bench" / "uncertainty.py"
)
assert _spec is not None and _spec.loader is not None
bench = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = bench
_spec.loader.exec_module(bench)


def test_a_calibration_equal_to_the_truth_but_its_frame_has_no_error() -> None:
    truth = load_preset("paper-true")
    nominal = load_preset("paper-nominal").to_vector()
    x = truth.to_vector()
    i_d1, i_e1 = PARAMETER_NAMES.index("d1"), PARAMETER_NAMES.index("e1")
    assert abs(x[i_e1] - nominal[i_e1]) > 0.1  # the frames turn by more than 0.1°
    x[i_d1], x[i_e1] = nominal[i_d1], nominal[i_e1]
    free = ("a2", "hx")
    held = {n: "held" for n in PARAMETER_NAMES if n not in free}
    noise = NoiseModel.from_counts((16384, 16384, 8192, 4096, 4096))
    cal = KinematicModel.from_vector(x, beta_deg=truth.beta_deg).replace(
        covariance=CalibrationCovariance(free, np.eye(2) * 1e-4, held, noise)
    )
    arm = VirtualArm(truth, noise_deg=0.0)
    centre = np.array([[300.0, 50.0, 60.0], [250.0, -40.0, 90.0], [350.0, 120.0, 40.0]])
    gamma = arm.solve_ik(centre, np.broadcast_to([0.0, 0.0, -1.0], (3, 3)))
    design = SimpleNamespace(truth=truth, noise_deg=0.0)
    errors, cov = bench.held_out_points(design, SimpleNamespace(held_gamma=gamma), cal,
                                        np.random.default_rng(0))  # fmt: skip
    # one count of joint 1 at 400 mm is 0.15 mm: the rounding, and nothing of the 0.12° turn
    assert np.abs(errors).max() < 0.2, errors
    assert np.sqrt(np.mean(errors**2)) < 0.1
    assert cov.shape == (3, 3, 3)


def test_moved_poses_keep_each_groups_geometry_and_leave_the_plans_counts() -> None:
    """A hole pair moved stays a pair (tips as far apart, axes parallel); a cone-seat place's
    articulations still share one tip; the wrist's readings leave the plan's counts."""
    truth = load_preset("paper-true")
    arm = VirtualArm(truth, noise_deg=0.0)
    holes = np.array([[300.0, 50.0, 60.0], [330.0, 50.0, 60.0], [260.0, -40.0, 80.0]])
    holes = np.vstack([holes, holes + np.array([0.0, 30.0, 0.0])])  # three pairs, 30 mm apart
    down = np.broadcast_to([0.0, 0.0, -1.0], (6, 3))
    gamma = arm.solve_ik(holes, down)
    pair = np.tile(np.arange(3), 2)
    rng = np.random.default_rng(1)
    moved = bench.moved(truth, gamma, pair, rng, tilt_per_group=True)
    tip, axis = truth.tip_and_axis(readings_from_gamma(truth, moved))
    np.testing.assert_allclose(np.linalg.norm(tip[3:] - tip[:3], axis=1), 30.0, atol=1e-6)
    np.testing.assert_allclose(np.einsum("ni,ni->n", axis[3:], axis[:3]), 1.0, atol=1e-12)
    assert np.all(np.linalg.norm(tip - holes, axis=1) > 0.05)  # each pair went elsewhere
    count = 360.0 / 4096
    assert (
        np.mean(np.abs(np.mod(moved - gamma + 180, 360) - 180)[:, 3:]) > 2 * count
    )  # the wrist's rounding anew
    seat = arm.solve_ik(
        np.broadcast_to(holes[0], (4, 3)),
        [[0.6, 0.2, -1], [0.2, 0.6, -1], [-0.4, 0.3, -1], [0.3, -0.5, -1]],
    )
    moved_seat = bench.moved(truth, seat, np.zeros(4, dtype=np.int64), rng)
    tips, _ = truth.tip_and_axis(readings_from_gamma(truth, moved_seat))
    np.testing.assert_allclose(tips, np.broadcast_to(tips[0], tips.shape), atol=1e-6)
    assert np.linalg.norm(tips[0] - holes[0]) > 0.05
    assert np.array_equal(bench.moved(truth, gamma, pair, rng, move=False), gamma)


def test_the_default_design_is_what_the_guided_calibrate_plans() -> None:
    from idcmm.daemon.bench.budget import fit_budget
    from idcmm.daemon.bench.options import CalibrateOptions

    o = fit_budget(CalibrateOptions()).apply(CalibrateOptions())  # as the flow trims them
    d = bench.guided_default(0)
    assert (d.locations, d.validation, d.repeats) == (o.locations, o.validation, o.repeats)
    assert (d.places, d.held_places, d.articulations) == (
        o.cone_places,
        o.cone_held_out,
        o.articulations,
    )
    assert d.heights_mm == tuple(float(v) for v in o.heights.split(","))
    pl = bench.plan(d, extra_locations=4)
    assert len(pl.train) == o.locations
    assert len(pl.seats_gamma) == o.cone_places
    assert all(len(g) == o.articulations for g in pl.seats_gamma)
    assert len(pl.repeat_gamma[0]) == o.repeats
    # held out: the validation locations' and the extra ones' two holes, the held-out places
    assert len(pl.held_gamma) == 2 * (o.validation + 4) + o.cone_held_out * o.articulations


def test_a_joints_readings_across_its_wrap_are_told_apart() -> None:
    assert bench.across_wrap(np.array([359.0, 1.0, 358.5]))
    assert not bench.across_wrap(np.array([10.0, 30.0, 20.0]))
    assert not bench.across_wrap(np.array([90.0, 300.0, 200.0]))  # wide, but clear of 0/360
    assert bench.across_wrap(np.array([300.0, 80.0, 10.0]))


def test_the_replicate_interval_is_as_wide_as_the_replicates_allow() -> None:
    rng = np.random.default_rng(3)
    # 40 replicates, each a calibration whose points all fall in or out together
    inside = rng.random(40) < 0.95
    parts = [np.full(30, 0.5 if ok else 3.0) for ok in inside]
    lo, hi = bench.replicate_interval(parts, bench.within_2u, rng)
    share = float(np.mean(inside))
    half = 1.96 * np.sqrt(share * (1 - share) / 40)  # binomial over replicates, not points
    assert lo <= share <= hi
    assert hi - lo == pytest.approx(2 * half, rel=0.5)
    same = [np.full(30, 0.5) for _ in range(10)]
    assert bench.replicate_interval(same, bench.rms, rng) == [0.5, 0.5]


def test_seeds_pool_into_one_row_a_design_holding_every_seeds_sessions(tmp_path: Path) -> None:
    """A real (small) run of two seeds: the pooled row is the seeds' sessions together."""
    o = bench.RunOptions(replicates=2, spheres=1, held_out_locations=1)
    per_seed, pooled = bench.run_seeds([0, 1], o, tmp_path)
    assert [(r["seed"], r["design"]) for r in per_seed] == [
        (s, d.name) for s in (0, 1) for d in bench.designs(s)
    ]
    assert [r["design"] for r in pooled] == [d.name for d in bench.designs(0)]
    for row in pooled:
        mine = [r for r in per_seed if r["design"] == row["design"]]
        assert row["seeds"] == [0, 1]
        assert row["replicates"] == sum(r["replicates"] for r in mine) == 4
        for part in ("points", "spheres", "spheres_clear_of_wraps"):
            assert row[part]["n"] == sum(r[part]["n"] for r in mine)
        for part in ("points", "spheres"):
            for key in ("coverage_k2", "rms"):
                seen = [r[part][key] for r in mine]
                assert min(seen) - 1e-12 <= row[part][key] <= max(seen) + 1e-12
            lo, hi = row[part]["coverage_k2_95"]
            assert 0.0 <= lo <= row[part]["coverage_k2"] <= hi <= 1.0
        for i in range(3):
            seen = [r["points"]["per_axis_coverage_k2"][i] for r in mine]
            assert min(seen) <= row["points"]["per_axis_coverage_k2"][i] <= max(seen)
    rows = bench.table_rows(per_seed, pooled)
    assert len(rows) == len(per_seed) + len(pooled)
    assert all(len(r) == len(bench.TABLE_HEADER) for r in rows)
    assert rows[-1][0].startswith("pooled 0,1, ")


def test_seeds_are_read_from_a_comma_list_and_refused_clearly() -> None:
    assert bench.parse_seeds("0,1,2,3,4") == [0, 1, 2, 3, 4]
    assert bench.parse_seeds("7") == [7]
    with pytest.raises(argparse.ArgumentTypeError, match="--seeds: expected comma-separated"):
        bench.parse_seeds("0,x")
    with pytest.raises(argparse.ArgumentTypeError, match="given twice"):
        bench.parse_seeds("1,1")
