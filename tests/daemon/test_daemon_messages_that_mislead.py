"""Messages that said the wrong thing (issue 19, item 10): each now says what is wrong.

Every case runs the command as a user would (in-process through ``cli.main``,
real files, a real emulator on a pty for ``info``) and checks the one line on
stderr: the file, what is wrong with it and what was expected, with no
internal name (a temporary file, an exception class, a pydantic dump).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from driver_helpers import ControlledSource

from idcmm.calibration.geometry import frame_3point
from idcmm.calibration.simulation.experiment import simulate_preset
from idcmm.daemon.cli import main
from idcmm.daemon.digitising.framefile import frame_document, write_frame
from idcmm.driver.emulator import Emulator


def one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err and "Error:" not in err, err
    return lines[0]


@pytest.fixture
def not_a_folder(tmp_path: Path) -> Path:
    """A file where a folder is expected (like /etc/passwd in /etc/passwd/x)."""
    f = tmp_path / "passwd"
    f.write_text("root:x:0:0\n")
    return f


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return simulate_preset(
        tmp_path_factory.mktemp("sim"), seed=2, locations=20, validation=4, design="paper"
    )


def test_an_output_under_a_file_says_the_file_is_no_folder(not_a_folder, tmp_path, capsys):
    """Not "the folder … does not exist": it exists, as a file."""
    o, x, xy = (tmp_path / n for n in ("o.csv", "x.csv", "xy.csv"))
    o.write_text("x_mm,y_mm,z_mm\n0,0,0\n")
    x.write_text("x_mm,y_mm,z_mm\n20,0,0\n")
    xy.write_text("x_mm,y_mm,z_mm\n0,20,0\n")
    argv = ["frame", "define", "--method", "3-point", "--origin", str(o), "--x", str(x)]
    assert main([*argv, "--xy", str(xy), "--out", str(not_a_folder / "x")]) == 2
    line = one_line(capsys.readouterr().err)
    assert f"{not_a_folder} is a file, not a folder" in line and "does not exist" not in line


def test_simulate_refuses_an_output_under_a_file_before_simulating(not_a_folder, capsys):
    assert main(["calibrate", "simulate", "--out", str(not_a_folder / "demo")]) == 2
    line = one_line(capsys.readouterr().err)
    assert "is a file, not a folder" in line and "Errno" not in line


def test_an_install_target_under_a_file_is_not_called_a_permission_problem(not_a_folder, capsys):
    target = not_a_folder / "cal.json"
    argv = ["calibrate", "--emulate", "--yes", "--install", "--install-to", str(target)]
    assert main(argv) == 2  # refused before the arm is opened
    captured = capsys.readouterr()
    line = one_line(captured.err)
    assert f"{not_a_folder} is a file, not a folder" in line and "permission" not in line
    assert "Location 1" not in captured.out  # no collection started


def test_info_names_neither_a_temporary_file_nor_an_exception_class(not_a_folder, capsys):
    emu = Emulator(ControlledSource())
    try:
        port = emu.serve_pty()
        assert main(["info", "--port", port, "--nominal-out", str(not_a_folder / "n.json")]) == 2
    finally:
        emu.stop()
    line = one_line(capsys.readouterr().err)
    assert ".tmp" not in line and "is a file, not a folder" in line
    assert main(["info", "--port", str(not_a_folder.parent / "no-such-port")]) == 2
    line = one_line(capsys.readouterr().err)
    assert "ArmConnectionError" not in line and "no such port" in line


def test_a_file_of_another_kind_is_named_as_such(sim, tmp_path, capsys):
    """A calibration given as the session, a session as the nominal, a frame as the
    calibration: one short line naming both kinds, not "Invalid JSON: EOF" or a dump."""
    frame = tmp_path / "frame.json"
    pts = {"origin": [[0.0, 0, 0]], "x": [[20.0, 0, 0]], "xy": [[0.0, 20, 0]]}
    made = frame_3point(pts["origin"], pts["x"], pts["xy"])
    write_frame(frame, frame_document(made, "3-point", calibration=None, points=pts))
    out = str(tmp_path / "cal.json")
    cases = [
        (["calibrate", "solve", str(sim["nominal"]), "--nominal", str(sim["nominal"])],
         "idcmm-calibration/1 file, expected a session"),
        (["calibrate", "solve", str(sim["train"]), "--nominal", str(sim["train"])],
         "idcmm-session/1 file, expected a calibration"),
        (["calibrate", "solve", str(sim["train"]), "--nominal", str(frame)],
         "idcmm-frame/1 file, expected a calibration"),
    ]  # fmt: skip
    for argv, said in cases:
        assert main([*argv, "--out", out]) == 2, argv
        line = one_line(capsys.readouterr().err)
        assert said in line and len(line) < 200, line
        assert "Invalid JSON" not in line and "Extra inputs" not in line


def test_frame_define_from_plain_csvs_does_not_print_calibration_none(tmp_path, capsys):
    for name, xyz in (("o", "0,0,0"), ("x", "20,0,0"), ("xy", "0,20,0")):
        (tmp_path / f"{name}.csv").write_text(f"x_mm,y_mm,z_mm\n{xyz}\n")
    argv = ["frame", "define", "--method", "3-point", "--out", str(tmp_path / "f.json")]
    rc = main([
        *argv, "--origin", str(tmp_path / "o.csv"), "--x", str(tmp_path / "x.csv"),
        "--xy", str(tmp_path / "xy.csv"),
    ])  # fmt: skip
    assert rc == 0
    out = capsys.readouterr().out
    assert "None" not in out and "calibration unknown" in out


def test_a_torn_last_session_line_is_warned_about_once(sim, tmp_path, capsys):
    torn = tmp_path / "torn.jsonl"
    torn.write_bytes(sim["train"].read_bytes() + b'{"kind": "insertion", "loc')
    argv = ["calibrate", "solve", str(torn), "--nominal", str(sim["nominal"]), "--method", "lm"]
    main([*argv, "--out", str(tmp_path / "cal.json")])
    captured = capsys.readouterr()
    said = (captured.out + captured.err).count("last line is incomplete")
    assert said == 1, captured
