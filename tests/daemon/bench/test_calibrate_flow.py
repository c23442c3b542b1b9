"""The guided flow against the emulated arm, through the real driver over a pseudo-terminal.

Each test runs ``idcmmd calibrate --emulate`` (in-process, or as a process it
kills) with a small plan; the virtual operator does what the prompts say, and
a wrapper around it makes the mistakes a technician makes.
"""

from __future__ import annotations

import io
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.files import read_calibration, write_calibration
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import SessionWriter, read_session
from idcmm.daemon.bench.display import Display
from idcmm.daemon.bench.errors import GuideError
from idcmm.daemon.bench.operators import EmulatedOperator
from idcmm.daemon.bench.options import CalibrateOptions
from idcmm.daemon.bench.steps import Step
from idcmm.daemon.cli import build_parser, main
from idcmm.daemon.commands.calibrate import guided_flow

SMALL = ["--repeats", "1", "--locations", "3", "--validation", "1", "--no-solve"]
SMALL += ["--no-articulation"]  # the hole pairs' tests; the cone seat has its own below


def parse(*argv: str, cone_seat: bool = False):
    extra = [] if cone_seat else ["--no-articulation"]
    return build_parser().parse_args(["calibrate", "--emulate", "--yes", *extra, *argv])


def run(args, hook=None) -> tuple[int, str]:
    out = io.StringIO()
    code = guided_flow(args, Display(out, assume_yes=True), wrap=hook).run()
    return code, out.getvalue()


class Mistakes:
    """An emulated operator that errs once at chosen steps, then does it right."""

    def __init__(self, inner: EmulatedOperator, **at: int) -> None:
        self.inner = inner
        self.at = at
        self.done: list[str] = []

    def go_home(self) -> None:
        self.inner.go_home()

    def perform(self, step: Step, attempt: int) -> None:
        v = self.inner.virtual
        if attempt == 0 and step.index == self.at.get("hasty"):
            # press the pedal the moment the arm arrives: the window holds the motion
            settle, hold = v.settle_s, v.hold_s
            v.settle_s = v.hold_s = 0.0
            try:
                self.inner.perform(step, attempt)
            finally:
                v.settle_s, v.hold_s = settle, hold
            self.done.append("hasty")
            return
        if attempt == 0 and step.index == self.at.get("wrong_hole"):
            # the stylus goes into the hole it was in before
            self.inner.go_to(self.inner.target(step, attempt, hole=1 - step.hole))
            self.done.append("wrong_hole")
            return
        if attempt == 0 and step.index == self.at.get("off"):
            # seated, still, plausible, but the wrist sits 0.3° off: an outlier
            self.inner.go_to(self.inner.target(step, attempt) + np.array([0.0, 0.0, 0.0, 0.0, 0.3]))
            self.done.append("off")
            return
        if attempt == 0 and step.index == self.at.get("undo"):
            self.inner.press_undo()
            self.done.append("undo")
            return
        self.inner.perform(step, attempt)


def strip_times(path: Path) -> list[dict]:
    """The records without what depends on the clock: timestamps, and how many packets
    arrived in the still window (the line's timing, not the measurement)."""
    out = []
    for line in path.read_text().splitlines():
        doc = json.loads(line)
        for key in ("t", "created", "samples"):
            doc.pop(key, None)
        out.append(doc)
    return out


def pair_errors(model: KinematicModel, q0: np.ndarray, q1: np.ndarray, d: float) -> np.ndarray:
    p0, _ = model.tip_and_axis(q0)
    p1, _ = model.tip_and_axis(q1)
    return np.abs(np.linalg.norm(p0 - p1, axis=1) - d)


def test_plain_run_records_every_step_once(tmp_path):
    path = tmp_path / "s.jsonl"
    code, text = run(parse(*SMALL, "--session", str(path), "--seed", "4"))
    assert code == 0, text
    s = read_session(path)
    assert s.complete_locations(validation=False) == [0, 1, 2]
    assert s.complete_locations(validation=True) == [3]
    assert len(s.repeats) == 2 and not s.incomplete_locations()
    assert s.header.arm["serial"] == "EMU-PAPER"
    # every recorded pair is D apart under the true arm, within noise and quantisation
    q0, q1, _ = s.pairs()
    assert pair_errors(load_preset("paper-true"), q0, q1, 40.05).max() < 0.3
    assert "\r" not in text and "\x1b[" not in text  # plain lines when not a terminal


def test_moving_arm_refused_then_retaken(tmp_path):
    path = tmp_path / "s.jsonl"
    hooks: list[Mistakes] = []

    def hook(op):
        hooks.append(Mistakes(op, hasty=3))
        return hooks[0]

    code, text = run(parse(*SMALL, "--session", str(path), "--repeats", "0"), hook)
    assert code == 0 and hooks[0].done == ["hasty"]
    assert "hold still: joint" in text
    s = read_session(path)
    assert len(s.log) == 8  # the refused press left no record
    assert not s.incomplete_locations()


def test_implausible_insertion_rejected_and_retaken(tmp_path):
    path = tmp_path / "s.jsonl"
    hooks: list[Mistakes] = []

    def hook(op):
        hooks.append(Mistakes(op, wrong_hole=3))  # location 1, hole 1
        return hooks[0]

    code, text = run(parse(*SMALL, "--session", str(path), "--repeats", "0"), hook)
    assert code == 0 and hooks[0].done == ["wrong_hole"]
    assert "implausible: the holes come out 0.0" in text
    s = read_session(path)
    assert len(s.log) == 8
    q0, q1, _ = s.pairs([1])
    assert pair_errors(load_preset("paper-nominal"), q0, q1, 40.05)[0] < 3.0


def test_undo_pedal_cancels_the_last_record_and_asks_again(tmp_path):
    path = tmp_path / "s.jsonl"
    hooks: list[Mistakes] = []

    def hook(op):
        hooks.append(Mistakes(op, undo=2))  # at location 1 hole 0: undo location 0 hole 1
        return hooks[0]

    code, text = run(parse(*SMALL, "--session", str(path), "--repeats", "0"), hook)
    assert code == 0 and hooks[0].done == ["undo"]
    assert "undone: location 0, hole 1" in text
    s = read_session(path)
    kinds = [r.kind for r in s.log]
    assert kinds.count("undo") == 1 and kinds.count("insertion") == 9
    undo_at = kinds.index("undo")
    assert (s.log[undo_at].location, s.log[undo_at].hole) == (0, 1)
    assert (s.log[undo_at + 1].location, s.log[undo_at + 1].hole) == (0, 1)  # retaken first
    assert not s.incomplete_locations() and len(s.complete_locations()) == 4


def test_sigkill_at_a_random_insertion_then_resume_gives_the_same_session(tmp_path):
    argv = [sys.executable, "-m", "idcmm.daemon", "calibrate", "--emulate", "--yes", *SMALL]
    ref = tmp_path / "ref.jsonl"
    code, _ = run(parse(*SMALL, "--session", str(ref), "--seed", "11"))
    assert code == 0
    n_records = len(ref.read_text().splitlines()) - 1
    k = random.Random().randrange(1, n_records)  # kill once k records are on disk
    path = tmp_path / "killed.jsonl"
    proc = subprocess.Popen(
        [*argv, "--session", str(path), "--seed", "11"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if path.exists() and len(path.read_bytes().split(b"\n")) - 2 >= k:
                break
            time.sleep(0.005)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(10)
    written = len(path.read_text().splitlines()) - 1
    assert k <= written < n_records, (k, written)
    code, text = run(
        build_parser().parse_args(
            ["calibrate", "--emulate", "--yes", "--no-solve", "--resume", str(path)]
        )
    )
    assert code == 0, text
    assert f"{written} of {n_records} insertions already recorded" in text
    assert strip_times(path) == strip_times(ref), f"killed after {k} records"


def write_foreign_session(path: Path, serial: str, d: float = 40.05) -> None:
    with SessionWriter.create(
        path, hole_distance_mm=d, bounds_mm=(39.8, 40.2), arm={"serial": serial}, meta={}
    ):
        pass


def test_resume_refused_for_another_arm(tmp_path, capsys):
    path = tmp_path / "other.jsonl"
    write_foreign_session(path, "12345")
    with pytest.raises(GuideError, match="belongs to the arm with serial 12345"):
        run(parse("--resume", str(path), "--no-solve"))
    # and through the command line: exit 2 with the reason on stderr
    assert main(["calibrate", "--emulate", "--yes", "--resume", str(path)]) == 2
    assert "serial 12345" in capsys.readouterr().err
    assert len(path.read_text().splitlines()) == 1  # nothing was appended


def test_resume_refused_for_another_fixture(tmp_path):
    """Also: --home sends HOME_POS to the (emulated) arm before anything is taken."""
    path = tmp_path / "s.jsonl"
    code, text = run(
        parse(
            "--repeats",
            "0",
            "--locations",
            "2",
            "--validation",
            "0",
            "--no-solve",
            "--session",
            str(path),
            "--home",
        )
    )
    assert code == 0 and "Homed: the encoders now count from the home rest." in text
    for flag, value, reason in (
        ("--hole-distance", "50.0", "D = 40.05 mm"),
        ("--bounds", "39.9,40.1", "D bounds"),
    ):
        with pytest.raises(GuideError, match=reason):
            run(parse("--resume", str(path), "--no-solve", flag, value))
    code, text = run(parse("--resume", str(path), "--no-solve"))
    assert code == 0 and "4 of 4 insertions already recorded" in text


@pytest.mark.slow
def test_full_emulated_flow_refuses_an_outlier_at_the_prompt_then_remeasures_installs_threefold(
    tmp_path,
):
    """The default design; one insertion seated badly (the wrist 0.3° off) is refused at the
    prompt (or after the fact) and taken again, so the report flags nothing; a location
    re-measured on resume is taken again and the installed calibration is ≥ 3× better
    held-out."""
    target = tmp_path / "daemon" / "calibration.json"
    target.parent.mkdir()
    write_calibration(load_preset("paper-nominal"), target)  # the daemon's old file
    old = target.read_text()
    path = tmp_path / "s.jsonl"
    hooks: list[Mistakes] = []
    first = 2 * CalibrateOptions().repeats  # the repeats come first

    def hook(op):
        hooks.append(Mistakes(op, off=first + 2 * 5 + 1))  # location 5, hole 1
        return hooks[0]

    code, text = run(parse("--session", str(path)), hook)
    assert code == 0, text[-3000:]
    assert hooks[0].done == ["off"]
    s = read_session(path)
    refused = [(r.refused, r.location, r.hole) for r in s.refusals]
    assert ("insertion", 5, 1) in refused  # at the prompt, or after the fact by a review
    assert "held-out" in text and "location 5 stands out" not in text
    bad = s.refusals[refused.index(("insertion", 5, 1))].joint_deg
    assert s.insertions[(5, 1)].joint_deg != bad
    args = parse(
        "--resume", str(path), "--remeasure", "5", "--install", "--install-to", str(target)
    )
    code, text = run(args)
    assert code == 0, text[-3000:]
    assert f"installed {target}" in text
    assert (tmp_path / "daemon" / "calibration.json.bak").read_text() == old
    # independent check of the figure: nominal vs installed on the held-out pairs
    installed = read_calibration(target)
    q0, q1, _ = read_session(path).pairs(validation=True)
    before = pair_errors(load_preset("paper-nominal"), q0, q1, 40.05).mean()
    after = pair_errors(installed, q0, q1, 40.05).mean()
    assert after * 3 <= before, (before, after)


def test_remeasure_on_resume_takes_a_location_again(tmp_path):
    path = tmp_path / "s.jsonl"
    small = ["--repeats", "0", "--locations", "3", "--validation", "0", "--no-solve"]
    code, _ = run(parse(*small, "--session", str(path)))
    assert code == 0
    before = len(read_session(path).log)
    code, text = run(parse("--resume", str(path), "--remeasure", "1", "--no-solve"))
    assert code == 0, text
    s = read_session(path)
    tail = [(r.kind, r.location, r.hole) for r in s.log[before:]]
    assert tail == [("undo", 1, 0), ("undo", 1, 1), ("insertion", 1, 0), ("insertion", 1, 1)]
    assert s.complete_locations() == [0, 1, 2]
    with pytest.raises(GuideError, match="location 7 is not in this session"):
        run(parse("--resume", str(path), "--remeasure", "7", "--no-solve"))
    with pytest.raises(GuideError, match="--remeasure needs --resume"):
        run(parse("--session", str(tmp_path / "n.jsonl"), "--remeasure", "1"))


def test_bad_fixture_options_refused_before_anything_is_written(tmp_path):
    path = tmp_path / "s.jsonl"
    with pytest.raises(GuideError, match=r"within the bounds \[40.3, 40.5\]"):
        run(parse("--bounds", "40.3,40.5", "--session", str(path), "--no-solve"))
    with pytest.raises(GuideError, match="expected LO,HI"):
        run(parse("--bounds", "40", "--session", str(path), "--no-solve"))
    assert not path.exists()


def test_a_design_the_solve_would_refuse_is_refused_before_anything_is_measured(tmp_path):
    """Issue 18: 3 locations, no repeats, no cone seat once became an installed calibration."""
    path = tmp_path / "s.jsonl"
    small = ["--repeats", "0", "--locations", "3", "--validation", "1", "--install"]
    with pytest.raises(GuideError, match="plan at least 8"):
        run(parse(*small, "--session", str(path)))
    assert not path.exists()
