"""The running fit of the bench checks, refitted reading by reading."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.files import read_calibration
from idcmm.calibration.session import read_session
from idcmm.calibration.simulation.experiment import simulate_preset
from idcmm.calibration.solver.noise import NoiseModel
from idcmm.daemon.bench.running import RunningFit, pair_noise_mm


def _pairs(tmp_path: Path, locations: int) -> tuple[RunningFit, np.ndarray, np.ndarray, float]:
    paths = simulate_preset(
        tmp_path, design="guided", seed=2, locations=locations, validation=0, places=0,
        held_out_places=0,
    )  # fmt: skip
    session = read_session(paths["train"])
    q0, q1, _ = session.pairs()
    return RunningFit(read_calibration(paths["nominal"])), q0, q1, session.hole_distance_mm


def _fitted(fit: RunningFit, q0: np.ndarray, q1: np.ndarray, d: float) -> RunningFit:
    for _ in range(5):
        fit.refit((q0, q1), {}, d)
    return fit


def test_stand_out_pair_deleted_residual_is_the_fit_without_it(tmp_path: Path) -> None:
    """The review's deleted residual e/(1 − h) of the worst pair, from the leverage h of the
    fit holding it, is what a fit left without that pair finds there (refitted, not linearised)."""
    fit, q0, q1, d = _pairs(tmp_path, 14)
    nominal = fit.start
    worst = _fitted(fit, q0, q1, d).stand_out_pairs((q0, q1), d)
    assert worst is not None
    k, _, deleted_mm = worst
    keep = np.arange(len(q0)) != k
    without = _fitted(RunningFit(nominal), q0[keep], q1[keep], d)
    held_out, _ = without._pair_rows(q0[k : k + 1], q1[k : k + 1], d)
    assert deleted_mm > 0.05  # the pair the fit holding it explains best would test nothing
    assert abs(abs(float(held_out[0])) - deleted_mm) < 0.002


def test_refit_reading_by_reading_converges_like_a_fresh_fit(tmp_path: Path) -> None:
    """Each refit starts from the last; after every reading it must sit where a fit started
    afresh on the same readings does (a new pair of high leverage can move the fit far, and a
    fit left one Gauss–Newton step short misjudges the other pairs by several σ)."""
    warm, q0, q1, d = _pairs(tmp_path, 14)
    nominal = warm.start
    worst = 0.0
    for n in range(3, len(q0) + 1):
        warm.refit((q0[:n], q1[:n]), {}, d)
        fresh = _fitted(RunningFit(nominal), q0[:n], q1[:n], d)
        e_warm, _ = warm._pair_rows(q0[:n], q1[:n], d)
        e_fresh, _ = fresh._pair_rows(q0[:n], q1[:n], d)
        worst = max(worst, float(np.max(np.abs(e_warm - e_fresh))))
    assert worst < 0.003  # mm (one step short: 0.016), against pairs' noise of 0.07


def test_pair_noise_is_the_spread_of_pairs_read_with_that_noise(tmp_path: Path) -> None:
    """Each pair's distance noise by the physical model agrees with the spread of the distance
    over many simulated readings of the same pair (every joint of both holes off by its own
    normal draw, each ball seated off by an isotropic one), to the Monte Carlo's accuracy."""
    fit, q0, q1, _ = _pairs(tmp_path, 6)
    noise = NoiseModel.from_counts((16384,) * 5, repeatability_deg=(0.004,) * 5)
    got = pair_noise_mm(fit, q0, q1, noise)
    rng = np.random.default_rng(7)
    n = 4000
    sd = noise.joint_sd_deg()
    for k in range(len(q0)):
        a = q0[k] + rng.normal(0.0, sd, (n, 5))
        b = q1[k] + rng.normal(0.0, sd, (n, 5))
        seat = rng.normal(0.0, noise.seating_hole_mm, (2, n, 3))
        dist = np.linalg.norm(fit.tips(a) + seat[0] - fit.tips(b) - seat[1], axis=1)
        assert abs(got[k] / dist.std() - 1.0) < 0.05, (k, got[k], dist.std())
    assert got.min() > 0.03 and got.max() < 0.12  # the emulated arm's: about 0.06 mm


def test_the_noise_floor_keeps_a_pair_at_its_physical_sigmas(tmp_path: Path) -> None:
    """A review judges a pair against at least its physical noise: when the residuals' scale
    comes out small, the pair's σ are its deleted residual over that noise, not over less."""
    fit, q0, q1, d = _pairs(tmp_path, 14)
    _fitted(fit, q0, q1, d)
    found = fit.stand_out_pairs((q0, q1), d)
    assert found is not None
    k, sig, deleted = found
    below = fit.stand_out_pairs((q0, q1), d, np.full(len(q0), fit.pair_mm / 2))
    assert below == (k, sig, deleted)  # a floor below the scale changes nothing
    above = fit.stand_out_pairs((q0, q1), d, np.full(len(q0), 2 * fit.pair_mm))
    assert above is not None and above[0] == k and above[2] == deleted
    assert above[1] == pytest.approx(sig / 2)


def test_the_prompt_judges_a_pair_against_at_least_its_physical_noise(tmp_path: Path) -> None:
    """The prompt's pair check takes a pair's noise as at least its physical distance noise
    (the review's floor): with the residuals' scale artificially low, the prediction's
    variance is the physical noise's square plus the fit's own, and a careful operator's pair
    2.4 σ off by that noise (refused at 2.5) is not refused at several σ."""
    fit, q0, q1, d = _pairs(tmp_path, 8)
    _fitted(fit, q0, q1, d)
    noise = NoiseModel.from_counts((16384, 16384, 8192, 4096, 4096))
    k = len(q0) - 1
    physical = float(pair_noise_mm(fit, q0[k : k + 1], q1[k : k + 1], noise)[0])
    fit.pair_mm = physical / 3  # a residual scale of a few pairs come out low
    e, j = fit._pair_rows(q0[k : k + 1], q1[k : k + 1], d)
    fit_var = float(j[0] @ fit.cov @ j[0])
    total = np.sqrt(physical**2 + fit_var)
    # D moved so that this pair's distance lies 2.4 of its physical σ above the prediction
    d_off = d + float(e[0]) - 2.4 * total
    low = fit.pair(q0[k], q1[k], d_off)
    floored = fit.pair(q0[k], q1[k], d_off, physical)
    assert float(floored.deviation[0]) == pytest.approx(2.4 * total)
    assert float(floored.sd[0]) ** 2 == pytest.approx(physical**2 + fit_var)
    assert floored.sigmas() == pytest.approx(2.4) and floored.sigmas() < 2.5
    assert low.sigmas() > 3.0  # without the floor: refused
    assert fit.pair(q0[k], q1[k], d_off, physical / 10).sigmas() == pytest.approx(low.sigmas())
