"""Reports of a solve: one angle convention, (−180°, 180°], whatever the nominal stores."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.model import PARAMETER_NAMES, PARAMETER_UNITS, wrap_deg
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import read_session
from idcmm.calibration.solver.calibrate import calibrate_session
from idcmm.calibration.solver.fit import FitOptions, Method
from idcmm.calibration.solver.report import format_table, report_json


@pytest.mark.parametrize(
    ("angle", "wrapped"),
    [(359.9, -0.1), (270.0, -90.0), (180.0, 180.0), (-180.0, 180.0), (540.0, 180.0),
     (-0.25, -0.25), (90.0, 90.0), (-270.0, 90.0), (720.5, 0.5)],
)  # fmt: skip
def test_wrap_deg_is_the_half_open_interval(angle: float, wrapped: float) -> None:
    assert wrap_deg(angle) == pytest.approx(wrapped, abs=1e-9)
    assert math.isclose(math.cos(math.radians(angle)), math.cos(math.radians(wrap_deg(angle))),
                        abs_tol=1e-12)  # fmt: skip


def test_the_table_and_the_json_print_angles_in_one_convention(noisy: dict[str, Path]) -> None:
    """The paper's nominal stores alpha as 0 … 360 (359.9 after a solve), an arm's EEPROM
    as ±180 (−0.1): the reports print −0.1 for both."""
    cal = calibrate_session(
        read_session(noisy["train"]), load_preset("paper-nominal"), FitOptions(method=Method.LM)
    )
    x = np.asarray(cal.result.x)
    angles = [i for i, n in enumerate(PARAMETER_NAMES) if PARAMETER_UNITS[n] == "deg"]
    assert any(x[i] > 180.0 for i in angles), "the case needs an angle stored above 180°"
    values = json.loads(report_json(cal))["parameters"]
    table = format_table(cal).splitlines()
    for i in angles:
        name = PARAMETER_NAMES[i]
        assert -180.0 < values[name]["value"] <= 180.0
        assert values[name]["value"] == pytest.approx(wrap_deg(x[i]))
        row = next(line for line in table if line.split()[:1] == [name])
        assert float(row.split()[1]) == pytest.approx(wrap_deg(x[i]), abs=1e-5)
