"""The fit's covariance against the estimator's own, derived apart under the true noise.

A least-squares estimate ``θ̂ = θ − A Jᵀ r`` (``A = (JᵀJ)⁻¹`` with the prior's
rows, ``J`` whitened by the *stated* noise model) has, to first order, the
covariance ``A Jᵀ M J A`` when the data's whitened residuals really have the
covariance ``M`` (identity only if the stated noise is the true one). That
sandwich is computed here from the true noise, without the fit's a-posteriori
variance; the fit states ``s² A`` with ``s² = χ² / dof``. A stated noise too
large for every joint alike is what a session's few repeats under coarse
rounding often give: the factor must take it back out, on hole pairs and
articulations alike (one factor, no per-kind one, is what the data ask).
"""

from __future__ import annotations

import numpy as np
import pytest

from idcmm.calibration.planning.articulations import plan_cone_seats
from idcmm.calibration.planning.design import make_plan
from idcmm.calibration.presets import load_preset
from idcmm.calibration.simulation.virtual_arm import VirtualArm
from idcmm.calibration.solver.estimate import weighted_problem
from idcmm.calibration.solver.fit import FitData, FitOptions, Method, choose_free, fit
from idcmm.calibration.solver.identify import covariance
from idcmm.calibration.solver.noise import NoiseModel

TRUE_SD_DEG = 0.004
CONTINUOUS = (1 << 30,) * 5


def _noise(sd_deg: float) -> NoiseModel:
    return NoiseModel.from_counts(
        CONTINUOUS,
        repeatability_deg=(sd_deg,) * 5,
        seating_hole_mm=0.0,
        seating_cone_mm=0.0,
        repeat_dof=1000,  # measured: the fit must not estimate it again
    )


@pytest.fixture(scope="module")
def session() -> tuple:
    truth = load_preset("paper-true")
    plan = make_plan(truth, locations=18, validation=0, seed=3, heights_mm=(30.0, 80.0))
    arm = VirtualArm(truth, noise_deg=TRUE_SD_DEG, rng=np.random.default_rng(8))
    q0, q1 = arm.insert([loc.placement for loc in plan.training])
    seats = plan_cone_seats(truth, places=6, articulations=6, seed=3, heights_mm=(30.0, 80.0))
    spat = {
        k: arm.readings(np.array([a.gamma_deg for a in s.articulations]))
        for k, s in enumerate(seats)
    }
    return q0, q1, spat


def _sandwich(q0, q1, spat, stated: NoiseModel, x: np.ndarray) -> tuple:
    """A and A Jᵀ M J A (the parameters and the places' points), the data's rows of J, and
    the free parameters' scales."""
    nominal = load_preset("paper-nominal")
    x_nom = nominal.to_vector()
    data = FitData.build(q0, q1, spat, nominal.beta_deg)
    free, _, _ = choose_free(data.holes, x_nom, arts=data.arts)
    problem, _ = weighted_problem(data.holes, data.arts, x_nom, free, stated, 1.0)
    _, j = problem.residuals_and_jacobian(problem.theta_of(x))
    a = covariance(j, 1.0)
    truth = _noise(TRUE_SD_DEG)
    sh = truth.hole_covariance(problem.holes.reading_jacobian(x_nom))
    sa = truth.tip_covariance(problem.arts.reading_jacobian(x_nom))
    blocks = [problem.w_holes[i] @ sh[i] @ problem.w_holes[i].T for i in range(len(sh))]
    blocks += [problem.w_arts[i] @ sa[i] @ problem.w_arts[i].T for i in range(len(sa))]
    m = np.zeros((j.shape[0], j.shape[0]))
    at = 0
    for b in blocks:
        m[at : at + len(b), at : at + len(b)] = b
        at += len(b)  # the prior's rows last: no noise
    return a, a @ j.T @ m @ j @ a, j[:at], problem.scales


@pytest.mark.parametrize("factor", [1.0, 2.5])
def test_the_stated_covariance_is_the_estimators_under_the_true_noise(
    session: tuple, factor: float
) -> None:
    q0, q1, spat = session
    stated = _noise(factor * TRUE_SD_DEG)
    result = fit(q0, q1, load_preset("paper-nominal"), spat=spat,
                 options=FitOptions(method=Method.LM), noise=stated)  # fmt: skip
    a, true, j, scales = _sandwich(q0, q1, spat, stated, result.x)
    n = len(result.free)
    s2 = result.chi2.data / result.chi2.dof
    # the fit states s² A: its a-posteriori variance times the stated noise's covariance
    np.testing.assert_allclose(result.covariance, s2 * a[:n, :n] * np.outer(scales, scales),
                               rtol=1e-6, atol=1e-15)  # fmt: skip
    # what the data determine (the fit's predictions at its own records; the prior's weak
    # directions, where the noise-only sandwich knows nothing of the prior, weigh little)
    predicted = float(np.trace(j @ true @ j.T))
    band = 3.0 * np.sqrt(2.0 / result.chi2.dof)  # the χ²'s own scatter
    assert abs(s2 * float(np.trace(j @ a @ j.T)) / predicted - 1.0) < band
    # without the factor the over-stated noise would stay in the covariance, factor² too much
    assert float(np.trace(j @ a @ j.T)) / predicted == pytest.approx(factor**2, rel=0.05)
    # each kind's χ² per record agrees with the other's (as on the uncertainty bench)
    h, art = result.chi2.holes, result.chi2.articulations
    n_h, n_a = 3 * len(q0), 3 * sum(len(v) for v in spat.values())
    assert h / n_h == pytest.approx(art / n_a, rel=3 * np.sqrt(2 / n_h + 2 / n_a))
