"""The noise model against independent derivations: q²/12, robust repeats, Monte Carlo."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.model import KinematicModel
from idcmm.calibration.planning.placements import plan_placements
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import SessionWriter, read_session
from idcmm.calibration.simulation.virtual_arm import VirtualArm
from idcmm.calibration.solver.cost import FixtureCost
from idcmm.calibration.solver.noise import (
    THREEDX_COUNTS_PER_REV,
    NoiseModel,
    budget,
    noise_from_session,
    repeatability_from_repeats,
    resolution_deg,
    robust_scale,
    rounded_spread,
)

SIGMA = np.array([0.003, 0.004, 0.005, 0.006, 0.002])


def test_resolution_is_one_count_over_root_twelve() -> None:
    # by hand: a 4096-count wrist steps 360/4096 = 0.087890625°, variance q²/12
    assert pytest.approx(0.000643730163574, rel=1e-12) == 0.087890625**2 / 12
    res = resolution_deg(THREEDX_COUNTS_PER_REV)
    assert res[4] ** 2 == pytest.approx(0.000643730163574, rel=1e-12)
    assert res[2] ** 2 == pytest.approx((360 / 8192) ** 2 / 12, rel=1e-12)
    assert res[0] == pytest.approx(0.0063429595, rel=1e-8)
    # a uniform rounding error of one count has that standard deviation
    u = np.random.default_rng(0).uniform(-0.5, 0.5, 200_000) * 360 / 4096
    assert u.std() == pytest.approx(res[4], rel=0.01)


def test_robust_scale_ignores_a_minority_of_gross_errors() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(0.0, 2.0, 4000)
    assert robust_scale(x) == pytest.approx(2.0, rel=0.05)
    x[:400] = 1e3  # 10 % gross errors
    assert robust_scale(x) == pytest.approx(2.0, rel=0.2)
    assert np.std(x) > 100


def test_repeatability_from_planted_repeats() -> None:
    rng = np.random.default_rng(2)
    fine = (1 << 30,) * 5  # no rounding to speak of
    pose = np.array([10.0, 120.0, 200.0, 359.999, 45.0])  # joint 4 wraps at 360
    groups = [np.mod(pose + rng.normal(0, 1, (16, 5)) * SIGMA, 360.0) for _ in range(2)]
    clean = repeatability_from_repeats(groups, fine)
    assert clean is not None and clean.dof == 30 and clean.rejected == ()
    np.testing.assert_allclose(clean.sd_deg, SIGMA, rtol=0.35)  # 30 dof: ±13 % per σ
    # a ball not seated in one repeat: 0.2° on two joints, 40 σ
    bad = [g.copy() for g in groups]
    bad[1][5, [1, 2]] += 0.2
    found = repeatability_from_repeats(bad, fine)
    assert found is not None and found.rejected == ((1, 5),) and found.dof == 29
    # exactly what the repeats give without the bad one
    without = repeatability_from_repeats([groups[0], np.delete(groups[1], 5, axis=0)], fine)
    assert without is not None
    np.testing.assert_allclose(found.sd_deg, without.sd_deg, rtol=1e-12)
    # the mean of many 4-repeat estimates of the variance is the variance: no bias
    est = []
    for _ in range(400):
        g = [pose + rng.normal(0, 1, (4, 5)) * SIGMA for _ in range(2)]
        r = repeatability_from_repeats(g, fine)
        assert r is not None and r.dof == 6
        est.append(np.square(r.sd_deg))
    np.testing.assert_allclose(np.mean(est, axis=0), SIGMA**2, rtol=0.12)


def test_rounded_spread_against_monte_carlo() -> None:
    # Independent of the harmonic series: repeats of poses spread uniformly within a
    # count, each read as q · round((θ + e) / q), their sample variance averaged.
    rng = np.random.default_rng(3)
    q = 360 / 16384
    for sigma in (0.0005, 0.004, 0.012, 0.05):
        theta = rng.uniform(0, q, 40_000)
        reads = np.round((theta[:, None] + rng.normal(0, sigma, (40_000, 6))) / q) * q
        v = reads.var(axis=1, ddof=1)
        assert rounded_spread(sigma, q) == pytest.approx(v.mean(), abs=4 * v.std() / 200)
    # the limits: one count's flips (q σ / √π, σ ≪ q) and Sheppard's σ² + q²/12 (σ ≫ q)
    assert rounded_spread(1e-5, q) == pytest.approx(q * 1e-5 / math.sqrt(math.pi), rel=1e-3)
    assert rounded_spread(3 * q, q) == pytest.approx(9 * q * q + q * q / 12, rel=1e-9)
    assert rounded_spread(0.0, q) == 0.0


def test_quantised_repeats_give_the_reading_variance() -> None:
    # The emulated arm's case: 16384 counts a turn (q = 0.022°), σ = 0.004° before
    # rounding, so most repeats of a pose read the same count. A reading of a pose
    # the solve sees is off by round(θ + e) − θ; over poses (θ uniform in a count) its
    # variance is σ² + q²/12, checked first by Monte Carlo, then the estimate against it.
    rng = np.random.default_rng(7)
    counts = (16384,) * 5
    q, sigma = 360 / 16384, 0.004
    theta = rng.uniform(0, q, 400_000)
    err = np.round((theta + rng.normal(0, sigma, theta.size)) / q) * q - theta
    truth = sigma**2 + q * q / 12
    assert np.mean(err**2) == pytest.approx(truth, rel=0.01)
    means = {}
    for n in (4, 16):
        sig2 = []
        for _ in range(150):  # sessions: two holes' repeats, each pose anywhere in its counts
            pose = rng.uniform(0, 300, (2, 1, 5))
            groups = np.round((pose + rng.normal(0, sigma, (2, n, 5))) / q) * q
            r = repeatability_from_repeats(list(groups), counts)
            assert r is not None and r.dof == 2 * (n - 1) and 1 <= r.noise_dof <= r.dof
            sig2.append(np.mean(np.square(r.sd_deg)))
        # σ² itself, within 4 standard errors of the mean of 150 sessions (≈ 7 % of σ²)
        assert np.mean(sig2) == pytest.approx(sigma**2, abs=4 * np.std(sig2) / math.sqrt(150))
        means[n] = float(np.mean(sig2)) + q * q / 12
        assert means[n] == pytest.approx(truth, rel=0.08)  # today's 0 would be 28 % short
        assert (
            np.mean(np.array(sig2) > 0) > 0.9
        )  # seen, not rounded away (4 repeats: ~4 % see no flip)
    assert means[4] == pytest.approx(means[16], rel=0.08)  # the same figures, 4 or 16 repeats


def test_rounded_repeats_take_the_resolution_away() -> None:
    counts = (4096,) * 5
    q = 360 / 4096
    rng = np.random.default_rng(3)
    # every repeat in one count: nothing beyond the rounding shown
    pose = np.array([113, 227, 341, 455, 568]) * q  # mid-count: rounding boundaries at ±q/2
    same = [np.round((pose + rng.normal(0, 0.002, (16, 5))) / q) * q for _ in range(2)]
    r = repeatability_from_repeats(same, counts)
    assert r is not None and r.sd_deg == (0.0,) * 5
    # jitter of several counts: the rounding adds q²/12 (Sheppard), which is taken away
    wide = []
    for _ in range(2):
        offsets = rng.uniform(0, q, 5)
        wide.append(np.round((pose + offsets + rng.normal(0, 3 * q, (400, 5))) / q) * q)
    r = repeatability_from_repeats(wide, counts)
    assert r is not None
    np.testing.assert_allclose(r.sd_deg, 3 * q, rtol=0.08)


@pytest.fixture(scope="module")
def truth() -> KinematicModel:
    return load_preset("paper-true")


def test_hole_covariance_against_monte_carlo(truth: KinematicModel) -> None:
    # Independent of the reading Jacobian: perturb the readings and seat the balls
    # anew, compute the five terms with the model's own forward kinematics.
    rng = np.random.default_rng(4)
    placements = plan_placements(3, rng, heights_mm=(30.0, 80.0), true_model=truth)
    q0, q1 = VirtualArm(truth, noise_deg=0.0).insert(placements, noise=False)
    noise = NoiseModel.from_counts((4096, 8192, 4096, 2048, 4096), repeatability_deg=SIGMA)
    noise = NoiseModel.from_counts(
        noise.counts_per_rev, repeatability_deg=SIGMA, seating_hole_mm=0.02
    )
    x = truth.to_vector()
    cov = noise.hole_covariance(FixtureCost.build(q0, q1).reading_jacobian(x))
    sd = noise.joint_sd_deg()
    draws = 20_000
    terms = np.empty((draws, 3, 5))
    for k in range(draws // 1000):
        e0 = rng.normal(size=(1000, 3, 5)) * sd
        e1 = rng.normal(size=(1000, 3, 5)) * sd
        p0, z0 = truth.tip_and_axis((q0[None] + e0).reshape(-1, 5))
        p1, z1 = truth.tip_and_axis((q1[None] + e1).reshape(-1, 5))
        p0 = p0 + rng.normal(0, 0.02, p0.shape)
        p1 = p1 + rng.normal(0, 0.02, p1.shape)
        block = slice(1000 * k, 1000 * (k + 1))
        terms[block, :, 0] = (40.05 - np.linalg.norm(p0 - p1, axis=1)).reshape(1000, 3)
        terms[block, :, 1] = (1 - np.sum(z0 * z1, axis=1)).reshape(1000, 3)
        terms[block, :, 2:] = np.cross(z0, z1).reshape(1000, 3, 3)
    for m in range(3):
        mc = np.cov(terms[:, m, :].T)
        keep = [0, 2, 3, 4]  # the dot term is second order: its linearised variance is ~0
        scale = np.sqrt(np.outer(np.diag(mc)[keep], np.diag(mc)[keep]))
        big = scale > 1e-3 * scale.max()
        np.testing.assert_allclose(
            (cov[m][np.ix_(keep, keep)] / scale)[big], (mc[np.ix_(keep, keep)] / scale)[big],
            atol=0.05,
        )  # fmt: skip
        assert cov[m][0, 0] == pytest.approx(mc[0, 0], rel=0.05)


def test_tip_covariance_adds_the_seat(truth: KinematicModel) -> None:
    from idcmm.calibration.solver.articulation import ArticulationCost

    q = np.array([[10.0, 120.0, 200.0, 40.0, 45.0], [30.0, 100.0, 210.0, 300.0, 145.0]])
    arts = ArticulationCost.build({0: q})
    p_jac = arts.reading_jacobian(truth.to_vector())
    noise = NoiseModel.from_counts((1 << 30,) * 5, repeatability_deg=SIGMA, seating_cone_mm=0.01)
    cov = noise.tip_covariance(p_jac)
    # finite differences of the model's tip, by each reading
    h = 1e-6
    for n in range(2):
        fd = np.empty((3, 5))
        for j in range(5):
            d = np.zeros(5)
            d[j] = h
            plus, minus = truth.tip_and_axis(q[n] + d)[0], truth.tip_and_axis(q[n] - d)[0]
            fd[:, j] = (plus - minus)[0] / 2 / h
        expect = fd @ np.diag(noise.joint_variance_deg2()) @ fd.T + 0.01**2 * np.eye(3)
        np.testing.assert_allclose(cov[n], expect, rtol=1e-5, atol=1e-12)


def test_json_round_trip_and_refusals() -> None:
    noise = NoiseModel.from_counts(THREEDX_COUNTS_PER_REV, repeatability_deg=SIGMA, repeat_dof=30)
    doc = json.loads(json.dumps(noise.to_json()))
    assert set(doc) >= {"resolution_deg", "repeatability_deg", "seating_hole_mm", "seating_cone_mm"}
    assert NoiseModel.from_json(doc) == noise
    assert doc["joint_sd_deg"] == pytest.approx(np.hypot(noise.resolution_deg, SIGMA).tolist())
    with pytest.raises(ValueError, match="resolution_deg"):
        NoiseModel.from_json({**doc, "resolution_deg": [0.001] * 5})
    with pytest.raises(ValueError, match="seating_hole_mm"):
        NoiseModel.from_json({k: v for k, v in doc.items() if k != "seating_hole_mm"})
    with pytest.raises(ValueError, match="non-negative"):
        NoiseModel.from_counts(THREEDX_COUNTS_PER_REV, seating_cone_mm=-1.0)


def _session(path: Path, counts, repeats: np.ndarray | None) -> None:
    with SessionWriter.create(
        path, hole_distance_mm=40.05, bounds_mm=(39.8, 40.2), counts_per_rev=counts
    ) as w:
        for k, row in enumerate(repeats if repeats is not None else []):
            for hole in (0, 1):
                w.insertion(
                    location=k,
                    hole=hole,
                    joint_deg=np.mod(row + 5.0 * hole, 360.0),
                    joint_std_deg=[0.0] * 5,
                    samples=10,
                    kind="repeat",
                )


def test_the_session_gives_counts_and_repeats(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    reps = np.array([10.0, 120.0, 200.0, 40.0, 45.0]) + rng.normal(0, 1, (16, 5)) * SIGMA
    _session(tmp_path / "a.jsonl", [1 << 30] * 5, reps)
    noise, warnings = noise_from_session(read_session(tmp_path / "a.jsonl"))
    assert warnings == [] and noise.repeat_dof == 30 and noise.repeatability_measured
    np.testing.assert_allclose(noise.repeatability_deg, SIGMA, rtol=0.4)
    assert "16 repeat" not in noise.repeatability_source  # 32 records: 16 pairs
    assert "32 repeat records" in noise.repeatability_source
    # an older session: no counts in the header, no repeats
    _session(tmp_path / "b.jsonl", None, None)
    noise, warnings = noise_from_session(read_session(tmp_path / "b.jsonl"))
    assert noise.counts_per_rev == THREEDX_COUNTS_PER_REV
    assert any("counts per revolution" in w and "3DX" in w for w in warnings)
    assert not noise.repeatability_measured and noise.repeatability_deg == (0.0,) * 5


def test_budget_parts_add_up_to_the_covariance(truth: KinematicModel) -> None:
    rng = np.random.default_rng(6)
    placements = plan_placements(4, rng, heights_mm=(30.0,), true_model=truth)
    q0, q1 = VirtualArm(truth, noise_deg=0.0).insert(placements, noise=False)
    g = FixtureCost.build(q0, q1).reading_jacobian(truth.to_vector())
    noise = NoiseModel.from_counts(THREEDX_COUNTS_PER_REV, repeatability_deg=SIGMA)
    dist, axis = budget(noise, g, None)
    cov = noise.hole_covariance(g)
    assert dist.total == pytest.approx(math.sqrt(np.mean(cov[:, 0, 0])), rel=1e-9)
    assert dist.seating == pytest.approx(math.sqrt(2) * noise.seating_hole_mm)
    in_plane = np.mean(np.trace(cov[:, 2:, 2:], axis1=1, axis2=2)) / 2
    assert axis.total == pytest.approx(math.degrees(math.sqrt(in_plane)), rel=1e-9)
    # at the wrist the coarse encoder (0.025°) outweighs the repeatability (0.006°, 0.002°)
    assert all(dist.resolution[j] > dist.repeatability[j] for j in (3, 4))
    keys = {"resolution_mm", "repeatability_mm", "seating_mm", "total_mm", "dominant"}
    assert set(dist.to_json()) == keys
    # the largest single part, named: the biggest of the ten joint shares and the seating
    shares = {**{f"resolution of joint {j + 1}": v for j, v in enumerate(dist.resolution)},
              **{f"repeatability of joint {j + 1}": v for j, v in enumerate(dist.repeatability)},
              "seating": dist.seating}  # fmt: skip
    assert dist.dominant() == max(shares, key=shares.__getitem__)
    assert dist.dominant().startswith("resolution")
