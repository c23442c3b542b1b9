"""The daemon's emulator presets: what each arm holds and where its demonstration points.

The tip and stylus direction come from the forward kinematics of the model the
preset's own EEPROM block describes (converted by ``calibration.sdk``), not
from the joint source that produced the angles.
"""

from __future__ import annotations

import numpy as np
import pytest

from idcmm.calibration.ik import gamma_from_readings
from idcmm.calibration.sdk import model_from_dh05
from idcmm.daemon.emulated import PRESETS, build_emulator
from idcmm.driver.urlhandler.protocol_emulator import preset_names


def _pose_track(preset: str) -> tuple[np.ndarray, np.ndarray, float]:
    """Tips (mm) and stylus directions over two demonstration cycles, and the shoulder height."""
    arm = PRESETS[preset](5)
    b = arm.dh05
    assert b is not None
    model = model_from_dh05(b.alpha_raw, b.a_mils, b.d_mils, b.beta_raw)
    flange = model.replace(tip_mm=(0.0, 0.0, 0.0))
    theta = np.array([arm.source.sample(t)[0] for t in np.linspace(0.0, 12.0, 241)])
    gamma = gamma_from_readings(model, theta)
    tip, _ = model.tip_and_axis(gamma)
    end, _ = flange.tip_and_axis(gamma)
    stylus = (tip - end) / np.linalg.norm(tip - end, axis=1)[:, None]
    return tip, stylus, model.joints[0].d_mm


@pytest.mark.parametrize("preset", ["paper", "3dx"])
def test_demonstration_points_the_stylus_down_at_a_part(preset: str) -> None:
    tip, stylus, shoulder_mm = _pose_track(preset)
    assert np.all(tip[:, 2] < shoulder_mm)  # below the shoulder
    assert np.all(tip[:, 2] > 0.0)  # above the table the base stands on
    assert np.all(np.hypot(tip[:, 0], tip[:, 1]) > 100.0)  # out in front of the base
    assert np.all(stylus[:, 2] < -0.7)  # pointing down


def test_presets_are_entry_points_and_build() -> None:
    assert {"paper", "3dx"} <= set(preset_names())
    emu = build_emulator("3dx", seed=1, baudrate=38400)
    try:
        assert emu.identity["serial"] == "40937" and emu.baudrate == 38400
    finally:
        emu.stop()
    paper = build_emulator("paper", seed=1, baudrate=115200)
    try:
        assert paper.identity["serial"] == "paper"
    finally:
        paper.stop()
