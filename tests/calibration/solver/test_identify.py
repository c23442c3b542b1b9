"""Identifiability on the paper preset: what rigid-motion invariance predicts, no more."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.model import INDEX_D, PARAMETER_NAMES
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import read_session
from idcmm.calibration.simulation.experiment import simulate_preset
from idcmm.calibration.solver.cost import FixtureCost
from idcmm.calibration.solver.identify import (
    PARAMETER_SCALES,
    analyse,
    covariance,
    perfect_fit_partner,
    scale_observability,
)


@pytest.fixture(scope="module")
def noise_free(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return simulate_preset(tmp_path_factory.mktemp("free"), seed=3, noise_deg=0.0)


def structural(session_path: Path, x: np.ndarray) -> np.ndarray:
    q0, q1, _ = read_session(session_path).pairs()
    return FixtureCost.build(q0, q1).residuals_and_jacobian(x, structural=True)[1]


def test_paper_preset_unidentifiable_set(noise_free: dict[str, Path]) -> None:
    truth = load_preset("paper-true")
    x = truth.to_vector()
    jac = structural(noise_free["train"], x)
    # D held (the certified distance): rigid motion of the base frame (e1, d1), the
    # tip sliding along the stylus (hz), and a5/d5 that duplicate the tip offset
    held = analyse(jac, [i for i in range(29) if i != INDEX_D])
    assert set(held.to_fix) == {"e1", "d1", "hz", "a5", "d5"}
    assert {d.name for d in held.unidentifiable} >= {"e1", "d1", "hz"}
    assert all(d.relative_singular_value < 1e-9 for d in held.unidentifiable)
    # the paper's parallel joints 2 and 3: identifiable, but the weakest direction
    weakest = held.weak[-1]
    assert set(list(weakest.coefficients)[:2]) <= {"d2", "d3"} or "d2" in weakest.name
    # (alpha2 is 0.115 deg from parallel on the true arm: nearly, not exactly, singular)
    assert 1e-12 < weakest.relative_singular_value < 1e-6
    # D free as well: the common scale joins them
    free_d = analyse(jac, range(29))
    assert len(free_d.to_fix) == 6 and "D" in free_d.to_fix
    assert scale_observability(jac, x, range(29)) < 1e-12


def test_rigid_motion_directions_are_exact_by_construction() -> None:
    # Independent check: rotating the base about z0 (e1) or shifting it along z0 (d1)
    # leaves every hole distance and axis angle as it was.
    truth = load_preset("paper-true")
    rng = np.random.default_rng(5)
    q0 = rng.uniform(0, 360, (10, 5))
    q1 = rng.uniform(0, 360, (10, 5))
    cost = FixtureCost.build(q0, q1)
    x = truth.to_vector()
    for name, step in (("e1", 7.0), ("d1", 5.0)):
        moved = x.copy()
        moved[PARAMETER_NAMES.index(name)] += step
        np.testing.assert_allclose(cost.terms(moved)[:, :2], cost.terms(x)[:, :2], atol=1e-9)


def test_perfect_fit_partner_removes_the_misfit(tmp_path: Path) -> None:
    paths = simulate_preset(tmp_path, seed=1, locations=10, validation=0)
    nominal = load_preset("paper-nominal").to_vector()
    q0, q1, _ = read_session(paths["train"]).pairs()
    before = FixtureCost.build(q0, q1).terms(nominal)
    q1p = perfect_fit_partner(nominal, q0, q1)
    after = FixtureCost.build(q0, q1p).terms(nominal)
    assert np.abs(before[:, 0]).max() > 0.01
    assert np.abs(after).max() < 1e-9
    assert np.abs(q1p - q1).max() < 5.0


def test_covariance_of_a_linear_fit_by_hand() -> None:
    # y = a + b t with unit noise: cov = s² (X^T X)^-1
    t = np.arange(6.0)
    jac = np.column_stack((np.ones_like(t), t))
    cov = covariance(jac, 2.0)
    np.testing.assert_allclose(cov, 2.0 * np.linalg.inv(jac.T @ jac))
    assert PARAMETER_SCALES.shape == (29,)
