"""The default guided flow on the emulated arm ends with an installed calibration.

The emulated arm reads 16384 counts a turn (0.022°) and its virtual operator
seats every step, repeats too, with 0.004° per joint: most repeats read the
same count. A noise model that takes that for "no repeatability" keeps only
the rounding's q²/12, and the solve's χ² comes out too big to install.
"""

from __future__ import annotations

import io
import re

import pytest

from idcmm.calibration.files import read_calibration
from idcmm.daemon.bench.display import Display
from idcmm.daemon.cli import build_parser
from idcmm.daemon.commands.calibrate import guided_flow


@pytest.mark.slow
def test_default_emulated_flow_measures_its_repeatability_and_installs(tmp_path):
    target = tmp_path / "daemon" / "calibration.json"
    argv = ["calibrate", "--emulate", "--yes", "--seed", "0", "--session", str(tmp_path / "s")]
    args = build_parser().parse_args([*argv, "--install", "--install-to", str(target)])
    out = io.StringIO()
    code = guided_flow(args, Display(out, assume_yes=True)).run()
    text = out.getvalue()
    assert code == 0, text[-3000:]
    found = re.search(r"repeatability \(16 repeat records.*\): ([0-9., ]+)\n", text)
    assert found is not None, text[-3000:]
    sd = [float(v) for v in found.group(1).split(",")]
    # the operator's 0.004° per seating, seen through the counts (not 0.0000)
    assert all(0.001 < v < 0.01 for v in sd), sd
    assert "verdict: accepted" in text, text[-3000:]
    assert f"installed {target}" in text
    read_calibration(target)  # a calibration file the daemon can read
