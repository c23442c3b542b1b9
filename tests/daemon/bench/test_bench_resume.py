"""Resuming a guided session (issue 19 items 1 and 15): the options that shape its outcome
are remembered, the printed command is complete, the interrupt says why, and the emulated
arm has one serial in every command."""

from __future__ import annotations

import contextlib
import io
import shlex

from idcmm.calibration.files import read_calibration
from idcmm.calibration.session import read_session
from idcmm.daemon.bench.display import Display
from idcmm.daemon.bench.operators import Operator
from idcmm.daemon.bench.steps import Step
from idcmm.daemon.cli import build_parser, main
from idcmm.daemon.commands.calibrate import guided_flow
from idcmm.daemon.commands.verify import verification_flow
from idcmm.daemon.config import Settings
from idcmm.daemon.emulated import EMULATED_SERIAL
from idcmm.daemon.service.serving import emulated_pty
from idcmm.driver.arm import Arm

# 10 locations: 3 without repeats cannot identify the arm, and the solve refuses such a
# design rather than install it (issue 18)
HOLES = ["--repeats", "0", "--locations", "10", "--validation", "2", "--no-articulation"]


class CtrlC:
    """The emulated operator, until the technician presses Ctrl-C at step ``at``."""

    at = 3

    def __init__(self, inner: Operator) -> None:
        self.inner = inner

    def go_home(self) -> None:
        self.inner.go_home()

    def perform(self, step: Step, attempt: int) -> None:
        if step.index == self.at:
            raise KeyboardInterrupt
        self.inner.perform(step, attempt)


def calibrate(*argv: str, wrap=None) -> tuple[int, str]:
    args = build_parser().parse_args(["calibrate", "--emulate", "--yes", *argv])
    out = io.StringIO()
    return guided_flow(args, Display(out, assume_yes=True), wrap=wrap).execute(), out.getvalue()


def test_ctrl_c_names_the_reason_and_a_complete_command_that_installs(tmp_path):
    session, target = tmp_path / "s.jsonl", tmp_path / "daemon" / "cal.json"
    code, text = calibrate(
        *HOLES, "--session", str(session), "--install", "--install-to", str(target), wrap=CtrlC
    )
    assert code == 130
    last = text.strip().splitlines()[-1]
    assert last.startswith("interrupted (Ctrl-C); everything recorded is in ")
    command = last.split("continue with ", 1)[1]
    argv = shlex.split(command)
    assert argv[:4] == ["idcmmd", "calibrate", "--emulate", "--resume"]
    assert "--install" in argv and argv[argv.index("--install-to") + 1] == str(target)
    assert read_session(session).header.meta["options"] == {
        "install": True,
        "install_to": str(target),
    }
    assert not target.exists()
    # resumed with nothing but the session: the remembered install happens
    code, text = calibrate("--resume", str(session))
    assert code == 0, text
    assert f"installed {target}" in text
    assert read_calibration(target).arm["serial"] == EMULATED_SERIAL


def test_an_option_given_again_wins_over_the_remembered_one(tmp_path):
    session = tmp_path / "s.jsonl"
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    code, _ = calibrate(*HOLES, "--session", str(session), "--out", str(first), wrap=CtrlC)
    assert code == 130
    code, text = calibrate("--resume", str(session), "--out", str(second))
    assert code == 0, text
    assert second.exists() and not first.exists()


def test_verify_resumed_without_its_mpes_still_gives_the_verdict(tmp_path):
    session = tmp_path / "v.jsonl"
    small = ["--locations", "2", "--places", "1", "--articulations", "3"]
    base = ["verify", "--emulate", "--yes", "--calibration", "preset:paper-true", "--json"]
    base += ["--decision-rule", "simple"]  # the true arm's preset states no U
    args = build_parser().parse_args(
        [*base, *small, "--session", str(session), "--mpe-length", "0.2", "--mpe-spat", "0.5"]
    )
    err = io.StringIO()
    assert verification_flow(args, Display(err, assume_yes=True), wrap=CtrlC).execute() == 130
    resume_hint = err.getvalue().strip().splitlines()[-1]
    assert "--mpe-length 0.2 --mpe-spat 0.5 --decision-rule simple" in resume_hint
    args = build_parser().parse_args(["verify", "--emulate", "--yes", "--resume", str(session)])
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = verification_flow(args, Display(io.StringIO(), assume_yes=True)).execute()
    report = out.getvalue()
    assert code == 0, report
    assert "Verdict for calibrated: PASS" in report and "MPE 0.2" in report
    assert "Decision rule: simple" in report  # remembered, as the MPEs are


def test_run_emulate_serves_the_serial_the_guided_flows_calibrate():
    with emulated_pty(Settings(), 0) as path:
        arm = Arm(path)
        try:
            info = arm.open()
        finally:
            arm.close()
    assert info.serial == EMULATED_SERIAL == "EMU-PAPER"


def test_mistakes_need_an_emulated_arm(capsys):
    assert main(["calibrate", "--port", "loop://", "--emulate-mistakes", "2", "--yes"]) == 2
    assert "needs --emulate" in capsys.readouterr().err
