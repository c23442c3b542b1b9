"""Installing a calibration where the daemon reads it, and refusing a worse one."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.files import read_calibration, write_calibration
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.planning.placements import plan_placements
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import read_session
from idcmm.calibration.simulation.experiment import write_session
from idcmm.calibration.simulation.virtual_arm import VirtualArm
from idcmm.calibration.solver.calibrate import calibrate_session
from idcmm.daemon.bench.arms import arm_source
from idcmm.daemon.bench.display import Display
from idcmm.daemon.bench.errors import GuideError
from idcmm.daemon.bench.install import emulated_install_path, install, install_target
from idcmm.daemon.bench.options import bench_options, install_options
from idcmm.daemon.cli import build_parser


def target_of(*argv: str) -> Path:
    """Where ``idcmmd calibrate ARGV --install`` would install, as the command decides it."""
    args = build_parser().parse_args(["calibrate", *argv])
    bench = bench_options(args)
    source = arm_source(bench.arm, bench.still, interactive=False)
    return install_target(install_options(args), own=source.own_calibration)


def solved(tmp_path: Path, nominal: KinematicModel, *, corrupt_deg: float = 0.0):
    """A real calibration of simulated sessions; ``corrupt_deg`` spoils the training data."""
    true = load_preset("paper-true")
    rng = np.random.default_rng(5)
    places = plan_placements(
        30, rng, heights_mm=(30.0, 80.0), wrist_flip="alternate", true_model=true
    )
    arm = VirtualArm(true, rng=rng)
    q0, q1 = arm.insert(places[:20])
    q1[:, 1] += corrupt_deg  # a shoulder reading off in every hole-1 insertion
    write_session(tmp_path / "train.jsonl", places[:20], q0, q1)
    v0, v1 = arm.insert(places[20:])
    write_session(tmp_path / "valid.jsonl", places[20:], v0, v1, validation=True)
    return calibrate_session(
        read_session(tmp_path / "train.jsonl"),
        nominal,
        validate=read_session(tmp_path / "valid.jsonl"),
    )


def test_install_refused_when_validation_got_worse(tmp_path):
    cal = solved(tmp_path, load_preset("paper-true"), corrupt_deg=0.05)
    assert cal.validation_after["mean_mm"] > cal.validation_before["mean_mm"]
    out = io.StringIO()
    target = tmp_path / "daemon" / "calibration.json"
    assert not install(cal, target, Display(out), reload_pid=None)
    assert "not installed" in out.getvalue() and "worse" in out.getvalue()
    assert not target.exists()


def test_install_keeps_a_backup_and_signals_the_daemon(tmp_path):
    cal = solved(tmp_path, load_preset("paper-nominal"))
    assert cal.validation_after["mean_mm"] < cal.validation_before["mean_mm"]
    target = tmp_path / "calibration.json"
    write_calibration(load_preset("paper-nominal"), target)
    old = target.read_text()
    flag = tmp_path / "hup"
    daemon = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import signal, sys, time\n"
            "signal.signal(signal.SIGHUP, lambda *a: open(sys.argv[1], 'w').write('reload'))\n"
            "print('ready', flush=True)\n"
            "time.sleep(20)\n",
            str(flag),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert daemon.stdout is not None and daemon.stdout.readline() == "ready\n"
        out = io.StringIO()
        assert install(cal, target, Display(out), reload_pid=daemon.pid)
        for _ in range(200):
            if flag.exists():
                break
            subprocess.run(["sleep", "0.01"], check=True)
        assert flag.read_text() == "reload"
    finally:
        daemon.kill()
        daemon.wait()
    assert (tmp_path / "calibration.json.bak").read_text() == old
    assert read_calibration(target).digest() == cal.model.digest()
    assert f"told idcmmd (pid {daemon.pid}) to reload" in out.getvalue()


def test_install_target_comes_from_the_daemon_settings(tmp_path):
    cal_path = tmp_path / "var" / "calibration.json"
    good = tmp_path / "idcmmd.toml"
    good.write_text(f'calibration = "{cal_path}"\n')
    assert target_of("--port", "loop://", "--config", str(good)) == cal_path
    bad = tmp_path / "arm.toml"
    bad.write_text('calibration = "arm"\n')
    with pytest.raises(GuideError, match="not a file"):
        target_of("--port", "loop://", "--config", str(bad))
    assert target_of("--emulate", "--install-to", "x/c.json") == Path("x/c.json")
    # where `idcmmd verify --emulate` finds it (the state folder, isolated in tests/conftest.py)
    assert target_of("--emulate") == emulated_install_path()
    assert emulated_install_path().is_relative_to(os.environ["XDG_STATE_HOME"])
