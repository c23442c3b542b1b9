"""A solved calibration keeps its covariance, the parameters it held and its noise model."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.files import read_calibration, write_calibration
from idcmm.calibration.model import PARAMETER_NAMES
from idcmm.calibration.session import read_session
from idcmm.calibration.simulation.experiment import simulate_preset
from idcmm.calibration.solver.calibrate import calibrate_session
from idcmm.calibration.solver.fit import FitOptions, Method


@pytest.fixture(scope="module")
def solved(tmp_path_factory: pytest.TempPathFactory) -> tuple:
    folder = tmp_path_factory.mktemp("solved")
    paths = simulate_preset(folder, seed=5, locations=20, validation=2)
    session = read_session(paths["train"])
    cal = calibrate_session(
        session, read_calibration(paths["nominal"]), FitOptions(method=Method.LM)
    )
    write_calibration(cal.model, folder / "cal.json")
    return cal, read_calibration(folder / "cal.json")


def test_the_file_holds_the_solves_covariance(solved: tuple) -> None:
    cal, back = solved
    cov = back.covariance
    assert cov is not None
    assert list(cov.free) == list(cal.result.free)
    assert set(cov.held) == set(cal.result.fixed)
    assert set(cov.free) | set(cov.held) == set(PARAMETER_NAMES)
    assert "rigid motion" in cov.held["e1"]
    # the diagonal is the solve's own uncertainty report, squared
    for name, sd in cal.result.uncertainty.items():
        assert cov.standard_uncertainty()[name] == pytest.approx(sd, rel=1e-12)


def test_the_noise_model_is_the_one_the_solve_weighted_with(solved: tuple) -> None:
    cal, back = solved
    weighted = np.asarray(cal.result.joint_noise["joint_deg"])
    np.testing.assert_allclose(back.covariance.noise.joint_sd_deg(), weighted, rtol=1e-9)
    assert back.covariance.noise.repeatability_source == cal.result.joint_noise["source"]


def test_a_pivoted_tip_leaves_no_stale_covariance(solved: tuple, tmp_path: Path) -> None:
    _, back = solved
    moved = back.replace(tip_mm=(0.0, 0.0, 140.0))
    write_calibration(moved, tmp_path / "moved.json")
    assert read_calibration(tmp_path / "moved.json").covariance is None
