"""Simulated sessions the solver's tests share (written once per module)."""

from __future__ import annotations

from pathlib import Path

import pytest

from idcmm.calibration.simulation.experiment import simulate_preset


@pytest.fixture(scope="module")
def noisy(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return simulate_preset(tmp_path_factory.mktemp("noisy"), seed=11)


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return simulate_preset(
        tmp_path_factory.mktemp("clean"), seed=4, noise_deg=0.0, heights_mm=(30.0, 90.0)
    )


@pytest.fixture(scope="module")
def guided(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return simulate_preset(tmp_path_factory.mktemp("guided"), seed=31, design="guided")
