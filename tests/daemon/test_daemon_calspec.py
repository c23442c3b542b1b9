"""The calibration spec (``arm`` | ``preset:NAME`` | path), parsed in one place."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from idcmm.calibration.fileio import FileFormatError
from idcmm.calibration.presets import load_preset, preset_path
from idcmm.daemon.calspec import CalibrationSpec, SpecKind, file_of, is_arm, parse_spec

DAEMON = Path(__file__).resolve().parents[2] / "daemon"


@pytest.mark.parametrize(
    ("text", "kind", "name"),
    [("arm", SpecKind.ARM, ""), ("preset:paper-true", SpecKind.PRESET, "paper-true"),
     ("cal.json", SpecKind.FILE, "cal.json"), ("/var/lib/idcmmd/arm", SpecKind.FILE,
     "/var/lib/idcmmd/arm"), ("./arm", SpecKind.FILE, "./arm")],
)  # fmt: skip
def test_each_spec_parses_to_its_kind_and_back(text, kind, name):
    spec = parse_spec(text)
    assert spec == CalibrationSpec(kind, name) and str(spec) == text


def test_a_preset_names_its_shipped_file_and_loads_it():
    spec = parse_spec("preset:paper-true")
    assert spec.path() == preset_path("paper-true")
    assert spec.load().digest() == load_preset("paper-true").digest()
    assert file_of("preset:paper-true") is None and file_of("arm") is None and file_of(None) is None
    assert file_of("c.json") == Path("c.json")
    assert is_arm("arm") and not is_arm("./arm") and not is_arm(None)


def test_an_unknown_preset_is_a_file_error_naming_the_spec_and_the_choices():
    with pytest.raises(FileFormatError) as err:
        parse_spec("preset:nope").path()
    assert "preset:nope" in str(err.value) and "paper-true" in str(err.value)
    with pytest.raises(ValueError, match="not a file"):
        parse_spec("arm").path()


def test_run_refuses_an_unknown_preset_in_one_line():
    proc = subprocess.run(
        [sys.executable, "-m", "idcmm.daemon", "run", "--emulate", "--calibration", "preset:nope"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr.strip()
    assert err.count("\n") == 0 and "no preset named 'nope'" in err, err


def test_no_other_daemon_module_parses_the_spec():
    """`arm` and `preset:` are decided in calspec.py alone (they were parsed in six places)."""
    pattern = re.compile(
        r"""startswith\(\s*["']preset:|removeprefix\(\s*["']preset:|== ["']arm["']"""
    )
    found = [
        f"{p.relative_to(DAEMON)}:{n}"
        for p in DAEMON.rglob("*.py")
        if p.name != "calspec.py"
        for n, line in enumerate(p.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert found == [], found
