"""The unit file: verified without warnings, exposure at or under 2.0 (systemd-analyze)."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from idcmm.daemon.config import Settings

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "systemd" / "idcmmd.service"


@pytest.fixture(scope="module")
def analyze() -> str:
    found = shutil.which("systemd-analyze")
    if found:
        return found
    try:
        subprocess.run(["apt-get", "update"], check=True, capture_output=True, timeout=300)
        subprocess.run(
            ["apt-get", "install", "-y", "--no-install-recommends", "systemd"],
            check=True,
            capture_output=True,
            timeout=600,
        )
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired, OSError) as exc:
        out = getattr(exc, "stderr", b"") or b""
        raise AssertionError(
            f"systemd-analyze is missing and Debian's systemd package could not be installed: "
            f"{exc}\n{out.decode(errors='replace')[-2000:]}"
        ) from exc
    found = shutil.which("systemd-analyze")
    assert found, "apt-get installed systemd but systemd-analyze is still not on PATH"
    return found


def _real_idcmmd() -> str:
    beside = Path(sys.executable).parent / "idcmmd"
    if beside.exists():
        return str(beside)
    found = shutil.which("idcmmd")
    assert found, "the idcmmd console script is not installed"
    return found


def _unit_copy(tmp_path: Path) -> Path:
    """The unit with ExecStart pointing at this installation's idcmmd, so verify can check it."""
    text = UNIT.read_text()
    assert "ExecStart=/usr/local/bin/idcmmd run" in text
    copy = tmp_path / "idcmmd.service"
    copy.write_text(text.replace("/usr/local/bin/idcmmd", _real_idcmmd()))
    return copy


def _verify(analyze: str, unit: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [analyze, "verify", "--man=no", "--recursive-errors=no", str(unit)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=unit.parent,
    )


def test_verify_prints_no_warnings(analyze: str, tmp_path: Path):
    r = _verify(analyze, _unit_copy(tmp_path))
    assert r.returncode == 0 and not r.stdout.strip() and not r.stderr.strip(), (
        f"systemd-analyze verify complained:\n{r.stdout}{r.stderr}"
    )


def test_verify_would_catch_a_misspelt_key(analyze: str, tmp_path: Path):
    """The check above can fail: a typo prints a warning (even when the exit status is 0)."""
    unit = _unit_copy(tmp_path)
    unit.write_text(unit.read_text().replace("WatchdogSec=", "WatchdoggSec="))
    r = _verify(analyze, unit)
    assert "WatchdoggSec" in r.stdout + r.stderr


def test_security_exposure_at_most_2(analyze: str, tmp_path: Path):
    unit = _unit_copy(tmp_path)
    r = subprocess.run(
        [analyze, "security", "--offline=true", str(unit)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", r.stdout + r.stderr)
    assert m, f"no exposure score in:\n{r.stdout}{r.stderr}"
    assert float(m.group(1)) <= 2.0, r.stdout


def test_unit_has_what_the_issue_asks():
    text = UNIT.read_text()
    for line in (
        "Type=notify",
        "WatchdogSec=",
        "Restart=on-failure",
        "SupplementaryGroups=dialout",
        "ProtectSystem=strict",
        "StateDirectory=idcmmd",
        "ConfigurationDirectory=idcmmd",
        "NoNewPrivileges=yes",
        "RestrictAddressFamilies=",
        "SystemCallFilter=",
        "DevicePolicy=closed",
    ):
        assert line in text, line


def test_example_toml_is_valid_settings():
    data = tomllib.loads((ROOT / "systemd" / "idcmmd.toml").read_text())
    s = Settings.model_validate(data)
    assert s.zenoh.listen == ["tcp/127.0.0.1:7447"] and not s.zenoh.multicast_scouting
    # every key of the example is documented with the same default the code has, bar examples
    defaults = Settings().model_dump()
    for k in ("baudrate", "tip_rate_hz", "watch_calibration", "points", "stream", "reconnect"):
        assert s.model_dump()[k] == defaults[k], k
