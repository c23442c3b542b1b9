"""``idcmmd emulate`` and ``idcmmd info`` as a user runs them: real subprocesses, real ptys."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from driver_helpers import ControlledSource

from idcmm.calibration.files import read_calibration
from idcmm.calibration.presets import load_preset
from idcmm.calibration.sdk import dh05_from_model, model_from_dh05
from idcmm.driver.arm import Arm
from idcmm.driver.emulator import Emulator
from idcmm.driver.params import DAN_3DX_BLOCK

IDCMMD = [sys.executable, "-m", "idcmm.daemon"]


def _start(*args: str) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen(
        [*IDCMMD, "emulate", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline().strip()
    if not line:
        proc.kill()
        raise AssertionError(
            f"no address printed; stderr: {proc.stderr.read() if proc.stderr else ''}"
        )
    return proc, line


def _stop(proc: subprocess.Popen[str], sig: int = signal.SIGINT) -> int:
    proc.send_signal(sig)
    try:
        return proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.fixture
def paper_emulator(tmp_path: Path) -> Iterator[str]:
    link = str(tmp_path / "microscribe")
    proc, address = _start("--pty", "--link", link, "--seed", "2")
    try:
        assert address == link
        yield address
    finally:
        assert _stop(proc) == 0


def test_emulate_paper_preset_on_a_pty(paper_emulator: str) -> None:
    with Arm(paper_emulator, timeout=1.0) as arm:
        info = arm.info
        assert info is not None and info.serial == "paper" and info.product_id == "MSCR"
        alpha, a, d, _beta = dh05_from_model(load_preset("paper-nominal"))
        assert info.dh05 is not None
        assert (list(info.dh05.alpha_raw), list(info.dh05.a_mils), list(info.dh05.d_mils)) == (
            alpha,
            a,
            d,
        )
        r1 = arm.read()
        arm.start_stream()
        readings = [arm.next_event(1.0) for _ in range(50)]
        arm.stop_stream()
        assert len(r1.joint_deg) == 5 and all(r is not None for r in readings)


def test_emulate_3dx_preset_on_tcp_and_sigterm() -> None:
    proc, address = _start("--tcp", "127.0.0.1:0", "--preset", "3dx", "--seed", "1")
    try:
        assert address.startswith("socket://127.0.0.1:")
        with Arm(address, timeout=1.0) as arm:
            assert arm.info is not None and arm.info.dh05 == DAN_3DX_BLOCK
            assert arm.read().counts[5] == 8416
    finally:
        assert _stop(proc, signal.SIGTERM) == 0


def test_emulate_refuses_bad_arguments() -> None:
    r = subprocess.run(
        [*IDCMMD, "emulate", "--tcp", "nohost"], capture_output=True, text=True, timeout=30
    )
    assert r.returncode == 2 and "HOST:PORT" in r.stderr
    r = subprocess.run(
        [*IDCMMD, "emulate", "--baud", "1234"], capture_output=True, text=True, timeout=30
    )
    assert r.returncode == 2 and "--baud must be one of" in r.stderr


def test_info_prints_identity_and_writes_the_nominal_calibration(tmp_path: Path) -> None:
    emu = Emulator(ControlledSource())
    try:
        path = emu.serve_pty()
        out = tmp_path / "nominal.json"
        r = subprocess.run(
            [*IDCMMD, "info", "--port", path, "--nominal-out", str(out), "--json"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert r.returncode == 0, r.stderr
        doc = json.loads(r.stdout)
        assert doc["serial"] == "40937" and doc["counts_per_rev"][:5] == [
            16384,
            16384,
            8192,
            4096,
            4096,
        ]
        assert doc["dh05"]["d_mils"] == list(DAN_3DX_BLOCK.d_mils)
        model = read_calibration(out)
        assert model.arm == {"product": "MicroScribe3D", "model": "DX", "serial": "40937"}
        b = DAN_3DX_BLOCK
        ref = model_from_dh05(b.alpha_raw, b.a_mils, b.d_mils, b.beta_raw)
        q = np.array([[305.4858, 137.0654, 301.8164, 0.1758, 280.6348]])
        assert model.tip_and_axis(q)[0][0] == pytest.approx([54.197, -51.843, 212.200], abs=1e-3)
        assert model.digest() == ref.replace(arm=model.arm).digest()
        text = subprocess.run(
            [*IDCMMD, "info", "--port", path], capture_output=True, text=True, timeout=30
        )
        assert text.returncode == 0
        assert "serial      40937" in text.stdout and "-5274" in text.stdout
    finally:
        emu.stop()


def test_info_reports_a_missing_port(tmp_path: Path) -> None:
    r = subprocess.run(
        [*IDCMMD, "info", "--port", str(tmp_path / "none")],
        capture_output=True,
        text=True,
        timeout=30,
    )
    # exit 2 as calibrate, verify and probe do for a port that will not open (issue 19,
    # item 12; was 1), and the message without the class name (item 10)
    assert r.returncode == 2
    assert "cannot open" in r.stderr and "ArmConnectionError" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
