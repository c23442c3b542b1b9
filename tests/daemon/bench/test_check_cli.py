"""``idcmmd check`` end to end: the emulated arm over a real pty, drifted on purpose."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shlex
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from idcmm.calibration.check import CHECK_ARTICULATIONS, CHECK_PAIRS
from idcmm.calibration.check_history import read_history
from idcmm.calibration.files import read_calibration, write_calibration
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import read_session
from idcmm.calibration.simulation.virtual_arm import PAPER_NOISE_DEG
from idcmm.calibration.solver.noise import NoiseModel
from idcmm.calibration.uncertainty import CalibrationCovariance
from idcmm.daemon.cli import main


def run(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["check", *argv])
    return rc, out.getvalue(), err.getvalue()


def true_calibration(path):
    """The emulated arm's true model, stating the noise its emulation has (an ideal
    calibration: what a check of a fresh, good calibration sees)."""
    noise = NoiseModel.from_counts((16384,) * 5, repeatability_deg=(PAPER_NOISE_DEG,) * 5)
    cov = CalibrationCovariance(("hx", "hy", "hz"), np.eye(3) * 0.002**2, {}, noise)
    write_calibration(load_preset("paper-true").replace(covariance=cov), path)
    return path


@pytest.fixture(scope="module")
def checks(tmp_path_factory):
    """A reference check, a second check, then one with joint 2's zero moved 0.02°."""
    folder = tmp_path_factory.mktemp("check")
    cal = true_calibration(folder / "calibration.json")
    base = ("--emulate", "--yes", "--calibration", str(cal))
    runs = []
    for seed, extra in (("1", ()), ("2", ()), ("4", ("--emulate-offset-deg", "0,0.02,0,0,0"))):
        session = folder / f"check-{seed}.jsonl"
        runs.append((*run(*base, "--seed", seed, "--session", str(session), *extra), session))
    return {"folder": folder, "cal": cal, "runs": runs}


def test_the_check_session_is_its_hole_pairs_and_one_seat(checks):
    session = read_session(checks["runs"][0][3])
    assert len(session.complete_locations()) == CHECK_PAIRS
    places = session.spat_readings()
    assert list(places) == [0] and len(places[0][0]) == CHECK_ARTICULATIONS


def test_a_fresh_calibration_is_consistent_and_the_first_check_is_the_reference(checks):
    rc, out, _, _ = checks["runs"][0]
    assert rc == 0, out
    assert "Verdict: CONSISTENT" in out and "this check is the reference" in out
    assert (checks["folder"] / "check-reference.json").is_file()
    rc, out, _, _ = checks["runs"][1]
    assert rc == 0, out
    assert "positions against the reference of" in out and "Verdict: CONSISTENT" in out


def test_a_drifted_joint_2_is_flagged_with_its_figure_and_what_to_do(checks):
    rc, out, _, _ = checks["runs"][2]
    assert rc == 1, out
    verdict = next(line for line in out.splitlines() if line.startswith("Verdict:"))
    assert verdict.startswith("Verdict: DRIFTED: joint 2's zero +0.0")
    assert "recalibrate (idcmmd calibrate --install)" in out


def test_every_check_is_in_the_history_beside_the_calibration(checks):
    history = read_history(checks["folder"] / "checks.jsonl")
    assert [h["verdict"] for h in history] == ["consistent", "consistent", "drifted"]
    last = history[-1]
    assert last["calibration"]["source"] == str(checks["cal"])
    assert last["worst"]["what"] == "joint 2's zero"
    shift, u = last["worst"]["value_deg"], last["worst"]["U_deg"]
    # 0.02° moved, found within the check's own uncertainty of it (U is k = 2)
    assert abs(shift - 0.02) < u and u < 0.01


def test_a_complete_check_is_evaluated_again_without_the_arm(checks, tmp_path):
    session = checks["runs"][1][3]
    history = tmp_path / "h.jsonl"
    rc, out, _ = run("--resume", str(session), "--calibration", str(checks["cal"]), "--json",
                     "--history", str(history))  # fmt: skip
    doc = json.loads(out)
    assert rc == 0 and doc["verdict"] == "consistent"
    assert doc["reference"]["new"] is True  # another history: its own reference
    assert len(read_history(history)) == 1


def test_a_calibration_without_covariance_or_none_at_all_is_refused(tmp_path):
    rc, _, err = run("--emulate", "--yes", "--calibration", "preset:paper-true")
    assert rc == 2 and "no covariance" in err
    rc, _, err = run("--port", "loop://", "--emulate-offset-deg", "0,0.02,0,0,0", "--yes")
    assert rc == 2 and "needs --emulate" in err


def test_a_first_check_that_fails_its_figures_is_no_reference(checks, tmp_path):
    """A stylus 1 mm off what the calibration says: the lengths and the seat disagree."""
    bent = tmp_path / "bent.json"
    model = read_calibration(checks["cal"])
    tip = (model.tip_mm[0] + 1.0, *model.tip_mm[1:])
    write_calibration(model.replace(tip_mm=tip, covariance=model.covariance), bent)
    history = tmp_path / "checks.jsonl"
    argv = ("--resume", str(checks["runs"][0][3]), "--calibration", str(bent))
    rc, out, _ = run(*argv, "--history", str(history))
    assert rc == 1 and "Verdict: DRIFTED: " in out and "stylus" in out
    assert read_history(history)[-1]["verdict"] == "drifted"
    assert not (tmp_path / "check-reference.json").exists()


class CtrlC:
    """The emulated operator, until the technician presses Ctrl-C at the third step."""

    def __init__(self, inner):
        self.inner = inner

    def go_home(self):
        self.inner.go_home()

    def perform(self, step, attempt):
        if step.index == 3:
            raise KeyboardInterrupt
        self.inner.perform(step, attempt)


def interrupted_check(*argv: str) -> tuple[int, str]:
    from idcmm.daemon.bench.display import Display
    from idcmm.daemon.cli import build_parser
    from idcmm.daemon.commands.check import check_flow

    args = build_parser().parse_args(["check", "--emulate", "--yes", *argv])
    out = io.StringIO()
    return check_flow(args, Display(out, assume_yes=True), wrap=CtrlC).execute(), out.getvalue()


def test_a_resumed_check_remembers_its_history_and_reference_options(checks, tmp_path):
    """--history and --new-reference shape where the verdict goes: the session keeps them,
    the printed command names them, and a resume with the session alone honours them."""
    session, history = tmp_path / "s.jsonl", tmp_path / "elsewhere" / "h.jsonl"
    history.parent.mkdir()
    cal = str(checks["cal"])
    code, text = interrupted_check("--calibration", cal, "--session", str(session),
                                   "--history", str(history), "--new-reference")  # fmt: skip
    assert code == 130, text
    command = text.strip().splitlines()[-1].split("continue with ", 1)[1]
    argv = shlex.split(command)
    assert argv[:5] == ["idcmmd", "check", "--emulate", "--resume", str(session)]
    assert argv[argv.index("--history") + 1] == str(history) and "--new-reference" in argv
    assert argv[argv.index("--calibration") + 1] == cal
    rc, out, err = run("--emulate", "--yes", "--resume", str(session))
    assert rc == 0, out + err
    assert [h["session"] for h in read_history(history)] == [str(session.resolve())]
    assert (history.parent / "check-reference.json").is_file()


def test_evaluating_a_check_again_adds_no_second_history_line(checks, tmp_path):
    session = tmp_path / "s.jsonl"
    session.write_bytes(checks["runs"][1][3].read_bytes())
    history = tmp_path / "h.jsonl"
    argv = ("--resume", str(session), "--calibration", str(checks["cal"]))
    argv += ("--history", str(history))
    rc, out, _ = run(*argv)
    assert rc == 0 and f"history: appended to {history}" in out
    rc, again, _ = run(*argv)
    assert rc == 0 and "Verdict: CONSISTENT" in again
    assert f"history: {history} already holds this check" in again
    assert len(read_history(history)) == 1
    rc, out, _ = run(*argv, "--json")
    assert rc == 0 and json.loads(out)["verdict"] == "consistent"
    assert len(read_history(history)) == 1


def test_ctrl_c_mid_check_keeps_the_readings_and_prints_a_command_that_finishes(checks, tmp_path):
    """A real SIGINT to the command's process group, as a terminal's Ctrl-C sends it."""
    session, history = tmp_path / "s.jsonl", tmp_path / "h.jsonl"
    idcmmd = [sys.executable, "-m", "idcmm.daemon"]
    argv = ["check", "--emulate", "--yes", "--calibration", str(checks["cal"])]
    argv += ["--session", session.name, "--history", history.name, "--new-reference"]
    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.STDOUT, "text": True}
    proc = subprocess.Popen([*idcmmd, *argv], cwd=tmp_path, start_new_session=True, **pipes)
    try:
        deadline = time.monotonic() + 60
        while not session.is_file() or len(session.read_text().splitlines()) < 3:
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[0]
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, out
    recorded = read_session(session)
    assert 1 <= len(recorded.insertions) < 2 * CHECK_PAIRS and not history.exists()
    last = out.strip().splitlines()[-1]
    assert last.startswith(f"interrupted (Ctrl-C); everything recorded is in {session.name}: ")
    command = shlex.split(last.split("continue with ", 1)[1])
    assert command[:2] == ["idcmmd", "check"]
    done = subprocess.run([*idcmmd, *command[1:]], cwd=tmp_path, capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    assert "Verdict: CONSISTENT" in done.stdout
    assert len(read_history(history)) == 1 and (tmp_path / "check-reference.json").is_file()


def test_a_history_that_is_another_file_is_refused_before_anything_is_written(checks, tmp_path):
    """A calibration (or any non-check file) given as --history is left as it was."""
    session, cal = checks["runs"][1][3], checks["cal"]
    wrong = tmp_path / "calibration.json"
    wrong.write_bytes(cal.read_bytes())
    rc, out, err = run("--resume", str(session), "--calibration", str(cal), "--history", str(wrong))
    assert rc == 2 and out == ""
    assert err.startswith(f"idcmmd check: --history {wrong}: this is an idcmm-calibration/1 file")
    assert "expected a check history (idcmm-check/1 JSON lines)" in err
    assert len(err.strip().splitlines()) == 1 and wrong.read_bytes() == cal.read_bytes()
    rc, _, err = run(
        "--resume", str(session), "--calibration", str(cal), "--history", str(tmp_path)
    )
    assert rc == 2 and "is a folder" in err
    rc, _, err = run("--emulate", "--yes", "--calibration", str(cal), "--history", str(wrong))
    assert rc == 2 and "idcmm-check/1" in err  # before the arm is even connected
    assert wrong.read_bytes() == cal.read_bytes()


def test_a_verification_session_is_not_taken_for_a_check(checks, tmp_path):
    session = tmp_path / "v.jsonl"
    argv = ["verify", "--emulate", "--yes", "--calibration", str(checks["cal"]), "--json"]
    argv += ["--locations", "1", "--places", "1", "--articulations", "3", "--session", str(session)]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert main(argv) == 0
    history = tmp_path / "h.jsonl"
    rc, out, err = run("--resume", str(session), "--calibration", str(checks["cal"]),
                       "--history", str(history))  # fmt: skip
    assert rc == 2 and out == "" and not history.exists()
    assert f"{session}: not a check session" in err and "idcmmd verify --resume" in err


def test_an_interrupted_json_check_continues_as_json(checks, tmp_path):
    session = tmp_path / "s.jsonl"
    argv = ("--calibration", str(checks["cal"]), "--session", str(session), "--json")
    code, text = interrupted_check(*argv)
    assert code == 130
    assert shlex.split(text.strip().splitlines()[-1])[-1] == "--json"


@pytest.mark.parametrize(
    ("content", "said"),
    [
        (None, "cannot read: No such file or directory"),
        (
            '{"format": "idcmm-frame/1"}',
            "format: this is an idcmm-frame/1 file, expected a calibration (idcmm-calibration/1)",
        ),
        ("NaN", "joints[0].a_mm: Input should be a finite number (got nan)"),
        ("Infinity", "joints[0].a_mm: Input should be a finite number (got inf)"),
    ],
)
def test_a_calibration_that_cannot_be_checked_is_one_line_exit_2(checks, tmp_path, content, said):
    cal = tmp_path / "cal.json"
    if content is not None and content.startswith("{"):
        cal.write_text(content)
    elif content is not None:
        doc = json.loads(checks["cal"].read_text())
        doc["joints"][0]["a_mm"] = "@"
        cal.write_text(json.dumps(doc).replace('"@"', content))
    session = tmp_path / "s.jsonl"
    rc, _, err = run("--emulate", "--yes", "--calibration", str(cal), "--session", str(session))
    assert rc == 2 and err == f"idcmmd check: {cal}: {said}\n"
    assert not session.exists()


def test_a_non_finite_hole_distance_is_one_line_and_exit_2(checks, capsys):
    for value in ("nan", "inf", "-1"):
        with pytest.raises(SystemExit) as stop:
            main(["check", "--emulate", "--yes", "--calibration", str(checks["cal"]),
                  "--hole-distance", value])  # fmt: skip
        err = capsys.readouterr().err
        assert stop.value.code == 2 and err.count("\n") == 1, err
        assert "--hole-distance: expected a finite number of mm > 0" in err
