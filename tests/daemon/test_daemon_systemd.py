"""The unit file: verified without warnings, exposure at or under 1.3 (systemd-analyze), and
the daemon still doing its whole job under the unit's own system call filter, address
families and /proc subset (``unit_sandbox``, since no systemd runs as PID 1 here)."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
import unit_sandbox
from daemon_helpers import copy_calibration, endpoint, free_port, notify_listener, session, wait_for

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


def _security(analyze: str, unit: Path, *extra: str) -> str:
    r = subprocess.run(
        [analyze, "security", "--offline=true", *extra, str(unit)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=unit.parent,
    )
    return r.stdout + r.stderr


def _exposure(analyze: str, unit: Path) -> float:
    out = _security(analyze, unit)
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", out)
    assert m, f"no exposure score in:\n{out}"
    return float(m.group(1))


def test_security_exposure_at_most_1_3(analyze: str, tmp_path: Path):
    assert _exposure(analyze, _unit_copy(tmp_path)) <= 1.3


def _rows(analyze: str, unit: Path) -> dict[str, float]:
    """systemd-analyze's exposure per check (0 where the check passes)."""
    rows = json.loads(_security(analyze, unit, "--json=short"))
    return {row["json_field"]: float(row["exposure"] or 0) for row in rows}


#: Issue 19 item 24: each setting as the unit writes it, the unit without it, and the check
#: of systemd-analyze that scores it.
HARDENING = {
    "ProcSubset=pid": ("ProcSubset=pid\n", "", "ProcSubset"),
    "~@resources": (" @resources\n", "\n", "SystemCallFilter_resources"),
    "no AF_NETLINK": ("AF_UNIX\n", "AF_UNIX AF_NETLINK\n", "RestrictAddressFamilies_AF_NETLINK"),
    "IPAddressAllow=localhost": (
        "IPAddressDeny=any\nIPAddressAllow=localhost\n",
        "",
        "IPAddressDeny",
    ),
}


@pytest.mark.parametrize("setting", HARDENING)
def test_each_hardening_setting_lowers_its_check(analyze: str, tmp_path: Path, setting: str):
    """Taking the setting out raises its own line of the score (none is a no-op line);
    the loopback allow list still scores 0.1, as any allow list does."""
    unit = _unit_copy(tmp_path)
    text = unit.read_text()
    line, without, field = HARDENING[setting]
    assert text.count(line) == 1, f"{line!r} is not in the unit once"
    with_it = _rows(analyze, unit)[field]
    unit.write_text(text.replace(line, without))
    assert _rows(analyze, unit)[field] > with_it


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


# ------------------------------------------------- the daemon under the unit's confinement
PROBE = """
import errno, os, socket
def refused(f):
    try:
        f()
    except OSError as e:
        return errno.errorcode[e.errno]
    return "allowed"
print(refused(lambda: socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, 0)))
print(refused(lambda: socket.socket(socket.AF_PACKET, socket.SOCK_RAW, 0)))
print(refused(lambda: socket.socket(socket.AF_INET6, socket.SOCK_STREAM).close()))
print(refused(lambda: os.sched_setaffinity(0, os.sched_getaffinity(0))))
print(refused(lambda: os.setpriority(os.PRIO_PROCESS, 0, 1)))
print(os.path.exists("/proc/cpuinfo"), os.path.exists("/proc/self/cgroup"))
"""


def test_the_sandbox_applies_what_the_unit_forbids(analyze: str):
    """Positive control for the test below: under ``unit_sandbox`` a netlink or packet
    socket, an affinity or a priority change fail as under systemd, /proc shows processes
    only, and IPv6 sockets still open."""
    r = subprocess.run(
        [*unit_sandbox.command(UNIT), sys.executable, "-c", PROBE],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.split("\n")[:6] == [
        "EAFNOSUPPORT",  # RestrictAddressFamilies without AF_NETLINK
        "EAFNOSUPPORT",
        "allowed",
        "EPERM",  # ~@resources, SystemCallErrorNumber=EPERM
        "EPERM",
        "False True",  # ProcSubset=pid
    ], r.stdout


def _datagrams(sock, until: str, timeout: float) -> list[str]:
    got: list[str] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not any(until in g for g in got):
        with contextlib.suppress(TimeoutError):
            got.append(sock.recv(4096).decode())
    return got


def test_daemon_does_its_job_under_the_units_confinement(analyze: str, tmp_path: Path):
    """Tips, both queryables, READY=1 and WATCHDOG=1 over the notify socket, a reload on
    SIGHUP and a clean stop, with the unit's system call filter, address families and /proc
    subset applied; nothing refused shows on stderr."""
    arm, port = f"unit{os.getpid()}", free_port()
    cal = copy_calibration(tmp_path)
    err_path = tmp_path / "stderr"
    with notify_listener(tmp_path / "notify", timeout=0.5) as notify, err_path.open("w") as err:
        env = {**os.environ, "NOTIFY_SOCKET": str(tmp_path / "notify"), "WATCHDOG_USEC": "1000000"}
        proc = subprocess.Popen(
            [*unit_sandbox.command(UNIT), sys.executable, "-m", "idcmm.daemon", "-v", "run",
             "--emulate", "--arm", arm, "--calibration", str(cal), "--listen", endpoint(port)],
            stdout=subprocess.DEVNULL, stderr=err, env=env,
        )  # fmt: skip
        try:
            assert any("READY=1" in d for d in _datagrams(notify, "READY=1", 30)), (
                err_path.read_text()
            )
            assert any("WATCHDOG=1" in d for d in _datagrams(notify, "WATCHDOG=1", 5))
            tips: list[bytes] = []
            with session(connect=[endpoint(port)], mode="client") as s:
                sub = s.declare_subscriber(
                    f"idcmm/{arm}/tip", lambda t: tips.append(t.payload.to_bytes())
                )
                wait_for(lambda: len(tips) >= 10, 15, what="tips from the confined daemon")
                keys = sorted(
                    str(r.ok.key_expr) for r in s.get(f"idcmm/{arm}/**", timeout=5) if r.ok
                )
                sub.undeclare()
            assert keys == [f"idcmm/{arm}/calibration", f"idcmm/{arm}/status"]
            assert "tip_mm" in json.loads(tips[-1])
            proc.send_signal(signal.SIGHUP)
            wait_for(lambda: "in force" in err_path.read_text(), 10, what="the reload on SIGHUP")
            proc.terminate()
            assert proc.wait(10) == 0, err_path.read_text()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    log = err_path.read_text()
    for refused in ("Operation not permitted", "not supported", "Traceback", "EPERM"):
        assert refused not in log, log
