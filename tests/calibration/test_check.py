"""The interim check's arithmetic against independent derivations, its reference and history."""

from __future__ import annotations

import json
from datetime import UTC, datetime

import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.stats import chi2

from idcmm.calibration.check import (
    ARTICULATION_S,
    INSERTION_S,
    PLACEMENT_S,
    SEAT_PLACEMENT_S,
    CheckReadings,
    _chi2,
    bench_time_s,
    evaluate_check,
    plan_check,
    read_reference,
    write_reference,
)
from idcmm.calibration.check_history import (
    Verdict,
    append_history,
    last_check,
    last_passed,
    read_history,
)
from idcmm.calibration.figure_uncertainty import Readings
from idcmm.calibration.presets import load_preset
from idcmm.calibration.solver.noise import NoiseModel
from idcmm.calibration.uncertainty import CalibrationCovariance

NOW = datetime(2026, 12, 25, 3, 0, tzinfo=UTC)
D = 40.05
J1 = np.array([1.0, 0.0, 0.0, 0.0, 0.0])


def model_with_covariance():
    noise = NoiseModel.from_counts((16384,) * 5, repeatability_deg=(0.004,) * 5)
    cov = CalibrationCovariance(("hx", "hy", "hz"), np.eye(3) * 0.002**2, {}, noise)
    return load_preset("paper-true").replace(covariance=cov)


def poses(n, seed=0):
    """``n`` varied poses inside the paper arm's working range (deg)."""
    rng = np.random.default_rng(seed)
    centre = np.array([35.0, 50.0, 330.0, 30.0, 160.0])
    return centre + rng.uniform(-25, 25, (n, 5))


def readings(q, m=3):
    """The first ``2m`` poses as hole pairs (alternating), the rest as the seat's."""
    return CheckReadings(
        Readings(q[0 : 2 * m : 2]), Readings(q[1 : 2 * m : 2]), Readings(q[2 * m :]), D
    )


def test_chi2_is_r_c_inverse_r_and_skips_the_directions_c_does_not_state():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(6, 6))
    cov = a @ a.T + 0.1 * np.eye(6)
    r = rng.normal(size=6)
    c = _chi2(r, cov)
    assert c.value == pytest.approx(float(r @ np.linalg.solve(cov, r)), rel=1e-10)
    assert (c.dof, c.limit) == (6, pytest.approx(chi2.ppf(0.99, 6)))
    # deviations from a mean of 4 points in 3-D: they sum to zero, 9 directions left
    centre = np.eye(4) - 1.0 / 4
    proj = np.kron(centre, np.eye(3))
    cov = proj @ (0.01 * np.eye(12)) @ proj
    dev = proj @ rng.normal(size=12)
    c = _chi2(dev, cov)
    assert c.dof == 9
    assert c.value == pytest.approx(float(dev @ dev) / 0.01, rel=1e-8)


def test_the_first_check_is_the_reference_and_one_of_another_calibration_is_not_used():
    model = model_with_covariance()
    q = poses(12)
    first = evaluate_check(readings(q), model, plan="p", reference=None, now=NOW)
    assert first.new_reference and first.positions is None
    np.testing.assert_allclose(first.reference.points_mm[0], model.tip_and_axis(q[:1])[0][0])
    again = evaluate_check(readings(q), model, plan="p", reference=first.reference, now=NOW)
    assert not again.new_reference and again.positions is not None
    assert again.positions.all.value == pytest.approx(0.0, abs=1e-18)
    other_plan = evaluate_check(readings(q), model, plan="q", reference=first.reference, now=NOW)
    assert other_plan.new_reference


def test_a_moved_joint_zero_is_found_by_its_size_and_named():
    """The shift estimated from the tips' first-order Jacobian against the true, finite move."""
    model = model_with_covariance()
    q = poses(12, seed=1)
    ref = evaluate_check(readings(q), model, plan="p", reference=None, now=NOW).reference
    moved = q + np.array([0.0, 0.02, 0.0, 0.0, 0.0])
    result = evaluate_check(readings(moved), model, plan="p", reference=ref, now=NOW)
    assert result.positions is not None
    shifts = [d.value for d in result.positions.zero_shifts]
    np.testing.assert_allclose(shifts, [0.0, 0.02, 0.0, 0.0, 0.0], atol=2e-5)
    assert result.verdict is Verdict.DRIFTED
    assert result.worst.what == "joint 2's zero" and "recalibrate" in result.advice
    # and each point moved as the arm's geometry says (finite difference, not the Jacobian)
    delta = model.tip_and_axis(moved)[0] - model.tip_and_axis(q)[0]
    order = [0, 2, 4, 1, 3, 5, *range(6, 12)]  # hole 0s, hole 1s, then the seat
    got = [d.value for d in result.positions.moved]
    np.testing.assert_allclose(got, np.linalg.norm(delta[order], axis=1), rtol=1e-9)


def true_readings(model, seed):
    """Three hole pairs exactly D apart (the second hole joint 1 turned, found by root
    finding on the tips) and six articulations all at one pose: figures of exactly 0."""
    q0 = poses(3, seed)
    pairs = []
    for q in q0:

        def gap(turn, q=q):
            tips = model.tip_and_axis(np.array([q, q + turn * J1]))[0]
            return float(np.linalg.norm(tips[0] - tips[1])) - D

        pairs.append(q + brentq(gap, 1e-6, 30.0) * J1)
    seat = np.repeat(poses(1, seed + 100), 6, axis=0)
    return CheckReadings(Readings(q0), Readings(np.array(pairs)), Readings(seat), D)


def with_noise(r, sd, rng):
    def one(x):
        return Readings(x.joint_deg + rng.normal(size=x.joint_deg.shape) * sd)

    return CheckReadings(one(r.hole0), one(r.hole1), one(r.seat), r.hole_distance_mm)


def test_readings_within_the_stated_noise_are_consistent_and_a_wrong_length_is_not():
    """Joint noise as stated: the figures' and the positions' χ² stay within their
    limits over many checks about as often as promised (1 % false alarms each), while a
    cuboid 1 mm off its certified length fails the figures."""
    model = model_with_covariance()
    sd = np.sqrt(model.covariance.noise.joint_variance_deg2())
    exact = true_readings(model, seed=2)
    first = evaluate_check(exact, model, plan="p", reference=None, now=NOW)
    assert first.figures.value == pytest.approx(0.0, abs=1e-12)
    rng = np.random.default_rng(5)
    ref = evaluate_check(with_noise(exact, sd, rng), model, plan="p", reference=None, now=NOW)
    values, drifted = [], 0
    for _ in range(60):
        r = evaluate_check(with_noise(exact, sd, rng), model, plan="p", reference=ref.reference,
                           now=NOW)  # fmt: skip
        values.append(r.figures.value)
        drifted += r.verdict is Verdict.DRIFTED
    # the figures' χ² averages its degrees of freedom (the noise is the stated one)
    assert 0.75 * ref.figures.dof < np.mean(values) < 1.25 * ref.figures.dof
    assert drifted <= 3
    long_d = CheckReadings(exact.hole0, exact.hole1, exact.seat, D + 1.0)
    bad = evaluate_check(long_d, model, plan="p", reference=None, now=NOW)
    assert not bad.figures.consistent and bad.verdict is Verdict.DRIFTED
    assert bad.worst.what.startswith("pair") and bad.worst.value == pytest.approx(-1.0)
    assert "stylus" in bad.advice


def test_the_check_takes_at_most_150_s_at_the_bench_by_the_time_model():
    plan = plan_check(load_preset("paper-nominal"))
    pairs, arts = len(plan.length), sum(len(p.articulations) for p in plan.spat)
    by_hand = pairs * PLACEMENT_S + 2 * pairs * INSERTION_S
    by_hand += len(plan.spat) * SEAT_PLACEMENT_S + arts * ARTICULATION_S
    assert bench_time_s(plan) == by_hand == 144.0


def test_reference_and_history_round_trip_and_a_torn_line_is_skipped(tmp_path):
    model = model_with_covariance()
    first = evaluate_check(readings(poses(12)), model, plan="p", reference=None, now=NOW)
    path = tmp_path / "state" / "check-reference.json"
    write_reference(first.reference, path)
    back = read_reference(path)
    assert back is not None and back.matches(model.digest(), "p", 12)
    np.testing.assert_array_equal(back.points_mm, first.reference.points_mm)
    assert read_reference(tmp_path / "none.json") is None
    history = tmp_path / "state" / "checks.jsonl"
    append_history(history, {"format": "idcmm-check/1", "verdict": "consistent", "n": 1})
    append_history(history, {"format": "idcmm-check/1", "verdict": "drifted", "n": 2})
    with history.open("a") as f:
        f.write(json.dumps({"format": "idcmm-check/1"})[:10])  # killed mid-write
    assert [h["n"] for h in read_history(history)] == [1, 2]
    assert last_check(history)["n"] == 2 and last_passed(history)["n"] == 1
    assert read_history(tmp_path / "nothing.jsonl") == [] and last_check(tmp_path / "x") is None
