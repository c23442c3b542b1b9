"""One rule for every output file (issue 19, item 5): an existing file is refused unless
``--overwrite``, and replacing one keeps the old as ``NAME.bak``.

``frame define --out`` and ``calibrate solve --out`` used to replace a file
silently where ``capture`` refused; each command is run here on real files
(``info`` against the emulator on a pty).
"""

from __future__ import annotations

from pathlib import Path

from driver_helpers import ControlledSource

from idcmm.calibration.files import read_calibration
from idcmm.calibration.simulation.experiment import simulate_preset
from idcmm.daemon.cli import main
from idcmm.daemon.digitising.framefile import read_frame
from idcmm.driver.emulator import Emulator

OLD = '{"precious": true}\n'


def refused_then_replaced(run, out: Path, capsys) -> None:
    """``run(*extra)`` refuses an existing ``out`` (exit 2, the file untouched), then with
    --overwrite replaces it and keeps the old one beside it."""
    out.write_text(OLD)
    assert run() == 2
    err = capsys.readouterr().err
    assert "exists" in err and "--overwrite" in err and f"{out.name}.bak" in err, err
    assert out.read_text() == OLD and not out.with_name(out.name + ".bak").exists()
    assert run("--overwrite") == 0, capsys.readouterr().err
    assert out.with_name(out.name + ".bak").read_text() == OLD
    assert out.read_text() != OLD


def test_frame_define(tmp_path, capsys):
    for name, xyz in (("o", "0,0,0"), ("x", "20,0,0"), ("xy", "0,20,0")):
        (tmp_path / f"{name}.csv").write_text(f"x_mm,y_mm,z_mm\n{xyz}\n")
    out = tmp_path / "frame.json"

    def run(*extra: str) -> int:
        return main(["frame", "define", "--method", "3-point", "--origin", str(tmp_path / "o.csv"),
                     "--x", str(tmp_path / "x.csv"), "--xy", str(tmp_path / "xy.csv"),
                     "--out", str(out), *extra])  # fmt: skip

    refused_then_replaced(run, out, capsys)
    read_frame(out)


def test_calibrate_solve(tmp_path, capsys):
    sim = simulate_preset(tmp_path / "sim", seed=3, locations=20, validation=4)
    out = tmp_path / "cal.json"

    def run(*extra: str) -> int:
        return main(["calibrate", "solve", str(sim["train"]), "--nominal", str(sim["nominal"]),
                     "--validate", str(sim["validate"]), "--method", "lm", "--out", str(out),
                     *extra])  # fmt: skip

    refused_then_replaced(run, out, capsys)
    read_calibration(out)


def test_info_nominal_out(tmp_path, capsys):
    out = tmp_path / "nominal.json"
    emu = Emulator(ControlledSource())
    try:
        port = emu.serve_pty()

        def run(*extra: str) -> int:
            return main(["info", "--port", port, "--nominal-out", str(out), *extra])

        refused_then_replaced(run, out, capsys)
    finally:
        emu.stop()
    assert read_calibration(out).arm["serial"] == "40937"


def test_calibrate_simulate_refuses_a_folder_with_files_unless_overwrite(tmp_path, capsys):
    folder = tmp_path / "demo"
    argv = ["calibrate", "simulate", "--out", str(folder), "--locations", "8", "--validation", "2",
            "--places", "0", "--held-out-places", "0"]  # fmt: skip
    assert main(argv) == 0
    capsys.readouterr()
    assert main(argv) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main([*argv, "--overwrite"]) == 0
