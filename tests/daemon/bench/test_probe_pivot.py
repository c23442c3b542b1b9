"""``idcmmd probe pivot`` against the emulated arm, through the real driver on a pseudo-terminal.

The emulated arm's stylus is the paper arm's true one (``paper-true``); the
calibration given to the pivot has the same kinematics but a tip 5.5 mm off
(a new stylus), so the pivot has to find the true tip again.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.files import read_calibration, write_calibration
from idcmm.calibration.presets import load_preset
from idcmm.daemon.cli import main

TRUE = load_preset("paper-true")


@pytest.fixture(scope="module")
def pivoted(tmp_path_factory) -> dict:
    folder = tmp_path_factory.mktemp("pivot")
    old = TRUE.replace(tip_mm=(TRUE.tip_mm[0] + 2.0, TRUE.tip_mm[1] - 1.0, TRUE.tip_mm[2] + 5.0))
    cal, installed = folder / "old.json", folder / "installed.json"
    write_calibration(old, cal)
    write_calibration(old, installed)
    out, session = folder / "new.json", folder / "pivot.jsonl"
    code = main(["probe", "pivot", "--emulate", "--yes", "--calibration", str(cal),
                 "--out", str(out), "--session", str(session), "--install",
                 "--install-to", str(installed)])  # fmt: skip
    return {"code": code, "cal": cal, "out": out, "session": session, "installed": installed,
            "old": old, "folder": folder}  # fmt: skip


@pytest.mark.slow
def test_pivot_on_the_emulator_recovers_the_true_tip(pivoted, capsys):
    assert pivoted["code"] == 0
    new = read_calibration(pivoted["out"])
    assert np.linalg.norm(np.subtract(new.tip_mm, TRUE.tip_mm)) < 0.05
    # only the tip changed, and the provenance says so
    old = pivoted["old"]
    np.testing.assert_array_equal(new.to_vector()[:25], old.to_vector()[:25])
    assert new.hole_distance_mm == old.hole_distance_mm and new.beta_deg == old.beta_deg
    prov = new.provenance or {}
    assert prov["method"].startswith("probe pivot: only tip_mm changed")
    assert prov["from_calibration"] == old.digest()
    assert prov["readings"] >= 20 and prov["spread_deg"] >= 20.0
    assert prov["max_mm"] >= prov["rms_mm"] > 0.0


@pytest.mark.slow
def test_install_is_the_new_file_and_keeps_the_old_as_backup(pivoted):
    installed = pivoted["installed"]
    assert installed.read_text() == pivoted["out"].read_text()
    backup = installed.with_name(installed.name + ".bak")
    assert read_calibration(backup).digest() == pivoted["old"].digest()


@pytest.mark.slow
def test_resume_alone_solves_again_and_refuses_a_narrow_swing(pivoted, capsys):
    capsys.readouterr()
    out2 = pivoted["folder"] / "again.json"
    argv = ["probe", "pivot", "--resume", str(pivoted["session"]), "--calibration",
            str(pivoted["cal"]), "--out", str(out2)]  # fmt: skip
    assert main(argv) == 0
    again = json.loads(out2.read_text())
    assert again["tip_mm"] == json.loads(pivoted["out"].read_text())["tip_mm"]
    out3 = pivoted["folder"] / "narrow.json"
    code = main([*argv[:-1], str(out3), "--min-spread", "85"])
    err = capsys.readouterr().err
    assert code == 1 and not out3.exists()
    assert "two directions" in err and "finish with: idcmmd probe pivot --resume" in err


def test_bad_output_is_refused_before_anything_starts(tmp_path, capsys):
    code = main(["probe", "pivot", "--emulate", "--yes", "--calibration", "preset:paper-true",
                 "--out", str(tmp_path / "missing" / "new.json")])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "does not exist" in err and len(err.strip().splitlines()) == 1
    assert not list(Path(tmp_path).iterdir())


def test_too_few_readings_is_bad_usage(tmp_path, capsys):
    code = main(["probe", "pivot", "--emulate", "--readings", "5", "--out",
                 str(tmp_path / "n.json")])  # fmt: skip
    assert code == 2 and "at least 20" in capsys.readouterr().err
