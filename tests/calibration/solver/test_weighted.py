"""The weighted problem: weights against Monte Carlo, Jacobian and coordinates against FD."""

from __future__ import annotations

import numpy as np
import pytest

from idcmm.calibration.ik import readings_from_gamma
from idcmm.calibration.model import INDEX_D, PARAMETER_NAMES, KinematicModel
from idcmm.calibration.planning.articulations import plan_articulations
from idcmm.calibration.planning.placements import plan_placements
from idcmm.calibration.presets import load_preset
from idcmm.calibration.simulation.virtual_arm import VirtualArm
from idcmm.calibration.solver.articulation import ArticulationCost
from idcmm.calibration.solver.cost import FixtureCost
from idcmm.calibration.solver.noise import NoiseModel
from idcmm.calibration.solver.stages import gauss_newton_coordinates
from idcmm.calibration.solver.weighted import Problem

SIGMA = np.array([0.003, 0.004, 0.005, 0.004, 0.006])
FREE = [i for i, n in enumerate(PARAMETER_NAMES) if n not in ("d1", "e1", "a5", "d5", "D")]


@pytest.fixture(scope="module")
def truth() -> KinematicModel:
    return load_preset("paper-true")


@pytest.fixture(scope="module")
def data(truth: KinematicModel) -> dict[str, object]:
    """Noise-free readings: 4 hole pairs and two cone-seat places (3 and 4 articulations)."""
    rng = np.random.default_rng(5)
    placements = plan_placements(4, rng, heights_mm=(30.0, 80.0), true_model=truth)
    q0, q1 = VirtualArm(truth, noise_deg=0.0).insert(placements, noise=False)
    seats = {}
    points = {}
    for place, (point, n) in enumerate((((250.0, 150.0, 30.0), 3), ((300.0, -180.0, 80.0), 4))):
        arts = plan_articulations(point, n, rng, truth)
        seats[place] = readings_from_gamma(truth, np.array([a.gamma_deg for a in arts]))
        points[place] = np.array(point)
    return {"q0": q0, "q1": q1, "seats": seats, "points": points}


def build(truth: KinematicModel, data: dict, *, at: np.ndarray | None = None) -> Problem:
    nominal = load_preset("paper-nominal").to_vector()
    holes = FixtureCost.build(data["q0"], data["q1"])
    arts = ArticulationCost.build(data["seats"])
    # joint noise SIGMA alone: encoders far finer, no seating scatter
    noise = NoiseModel.from_counts(
        (1 << 32,) * 5, repeatability_deg=SIGMA, seating_hole_mm=0.0, seating_cone_mm=0.0
    )
    return Problem.build(holes, arts, nominal, nominal, FREE, noise, weights_at=at)


def test_whitened_articulations_are_white_at_the_true_arm(truth: KinematicModel, data) -> None:
    # Monte Carlo, independent of the propagation: perturb the readings by the joint
    # noise, take the tips' residuals about the true seat point, whiten them.
    problem = build(truth, data, at=truth.to_vector())
    rng = np.random.default_rng(0)
    arts = problem.arts
    assert arts is not None
    centre = np.stack([data["points"][k] for k in arts.places])
    white = []
    for _ in range(3000):
        q = arts.q + rng.normal(size=arts.q.shape) * SIGMA
        p, _ = truth.tip_and_axis(q)
        white.append(np.einsum("nij,nj->ni", problem.w_arts, p - centre[arts.place]))
    w = np.array(white)  # (draws, N, 3)
    for i in range(arts.n_readings):
        cov = np.cov(w[:, i, :].T)
        np.testing.assert_allclose(cov, np.eye(3), atol=0.1)


def test_degrees_of_freedom_count_every_place_point(truth: KinematicModel, data) -> None:
    problem = build(truth, data)
    # hole pairs: distance and the two cross components across the stylus carry noise
    kept = np.count_nonzero(np.any(problem.w_holes != 0.0, axis=2), axis=1)
    assert kept.tolist() == [3, 3, 3, 3]
    assert problem.data_rows == 4 * 3 + 7 * 3
    assert problem.n_centres == 6
    assert problem.dof == max(4 * 3 + 7 * 3 - len(FREE) - 6, 1)


def test_cost_is_the_residual_vector_with_each_point_at_its_best(truth, data) -> None:
    problem = build(truth, data)
    x = truth.to_vector() + np.random.default_rng(1).normal(scale=0.02, size=29)
    x[[PARAMETER_NAMES.index(n) for n in ("d1", "e1", "a5", "d5")]] = problem.x_base[
        [PARAMETER_NAMES.index(n) for n in ("d1", "e1", "a5", "d5")]
    ]
    x[INDEX_D] = problem.x_base[INDEX_D]
    theta = problem.theta_of(x)
    r, _ = problem.residuals_and_jacobian(theta)
    assert problem.cost(x) == pytest.approx(float(r @ r), rel=1e-12)
    assert problem.cost_many(np.stack((x, x)))[1] == pytest.approx(float(r @ r), rel=1e-9)
    # any other point for a place costs more
    for k in range(3):
        other = theta.copy()
        other[len(FREE) + k] += 0.01
        r2, _ = problem.residuals_and_jacobian(other)
        assert float(r2 @ r2) > float(r @ r)


def test_jacobian_against_finite_differences(truth: KinematicModel, data) -> None:
    problem = build(truth, data)
    theta = problem.theta_of(truth.to_vector())
    theta[: len(FREE)] = problem.y_of(truth.to_vector())
    _, jac = problem.residuals_and_jacobian(theta)
    for k in range(theta.size):
        e = np.zeros(theta.size)
        e[k] = 1e-6
        fd = (
            problem.residuals_and_jacobian(theta + e)[0]
            - problem.residuals_and_jacobian(theta - e)[0]
        ) / 2e-6
        np.testing.assert_allclose(jac[:, k], fd, rtol=1e-5, atol=1e-4 * np.abs(fd).max())


def test_gauss_newton_coordinates_make_the_curvature_the_identity(truth, data) -> None:
    # The residuals with each place's point at its best, differentiated numerically
    # along the coordinate axes z: their Gram matrix must be the identity.
    problem = build(truth, data)
    x0 = problem.x_nominal.copy()
    v, s = gauss_newton_coordinates(problem, x0)
    y0 = problem.y_of(x0)

    def projected(z: np.ndarray) -> np.ndarray:
        x = problem.x_of(y0 + v @ (z / s))
        r, _ = problem.residuals_and_jacobian(problem.theta_of(x))
        return r

    n = len(FREE)
    jz = np.empty((projected(np.zeros(n)).size, n))
    for k in range(n):
        e = np.zeros(n)
        e[k] = 1e-4
        jz[:, k] = (projected(e) - projected(-e)) / 2e-4
    np.testing.assert_allclose(jz.T @ jz, np.eye(n), atol=2e-3)
