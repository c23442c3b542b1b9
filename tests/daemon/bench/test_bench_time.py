"""Bench time: the time model's count of a plan, the default design's budget, stopping early.

The model's figures are counted here from the options alone (one placement
per location, the repeats at the first one's, two insertions per pair, one
seat placement per place, one articulation per posture), independently of
the steps the flow makes.
"""

from __future__ import annotations

import contextlib
import io
import json
from dataclasses import replace

import pytest

from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import read_session
from idcmm.daemon.bench.calibration_plan import make_steps, new_session, plan_of
from idcmm.daemon.bench.display import Display
from idcmm.daemon.bench.options import CalibrateOptions, Remembered
from idcmm.daemon.bench.steps import StepKind
from idcmm.daemon.bench.timing import TIME_MODEL, work_done, work_planned
from idcmm.daemon.cli import build_parser, main
from idcmm.daemon.commands.calibrate import guided_flow


def by_hand(locations: int, validation: int, repeats: int, places: int, arts: int) -> float:
    """Seconds by the issue's time model: 20 s a placement, 6 s an insertion, 20 s a seat
    placement, 5 s an articulation. The repeats are taken where the first location is:
    the cuboid stays, one placement for both."""
    placements = locations + validation
    insertions = 2 * (locations + validation + repeats)
    return 20.0 * placements + 6.0 * insertions + 20.0 * places + 5.0 * places * arts


def test_the_old_default_took_41_minutes_and_the_new_one_fits_in_20(tmp_path):
    # the figure (its count had a placement for the repeats of their own)
    assert (by_hand(45, 15, 16, 6, 8) + 20.0) / 60 == pytest.approx(41.5, abs=0.05)
    args = build_parser().parse_args(["calibrate", "--emulate"])
    opts = guided_flow(args, Display(io.StringIO())).opts
    # the command's defaults are the options' defaults
    assert replace(opts, bench=CalibrateOptions().bench) == CalibrateOptions()
    nominal = load_preset("paper-nominal")
    writer, cal = new_session(
        opts, tmp_path / "s.jsonl", {"serial": "X"}, nominal, nominal,
        seed=0, remembered=Remembered(), emulated=True,
    )  # fmt: skip
    writer.close()
    steps = make_steps(cal)
    work = work_planned(steps)
    places = opts.cone_places + opts.cone_held_out
    expected = by_hand(opts.locations, opts.validation, opts.repeats, places, opts.articulations)
    assert work.seconds() == pytest.approx(expected)
    assert work.placements <= 25 and work.seconds() <= 20 * 60
    assert TIME_MODEL.placement_s == 20.0 and TIME_MODEL.articulation_s == 5.0
    # the first location is where the repeats were: the flow says the cuboid stays
    repeat, first = steps[0], next(s for s in steps if s.kind is StepKind.INSERTION)
    assert first.placement is repeat.placement and first.location == cal.plan.training[0].location


def run(argv: list[str]) -> tuple[int, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue() + err.getvalue()


@pytest.mark.slow
def test_targets_stop_the_training_parts_early_and_a_resume_keeps_the_stop(tmp_path):
    path = tmp_path / "s.jsonl"
    design = ["--locations", "14", "--validation", "2", "--repeats", "2", "--cone-places", "5",
              "--cone-held-out", "1", "--articulations", "4"]  # fmt: skip
    argv = ["calibrate", "--emulate", "--yes", *design, "--session", str(path), "--json",
            "--out", str(tmp_path / "cal.json"), "--target-hole-mm", "1",
            "--target-articulation-mm", "1"]  # fmt: skip
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        assert main(argv) == 0, err.getvalue()[-3000:]
    text = err.getvalue()
    assert "after 10 locations the predicted held-out hole error is" in text
    assert "skip the 8 readings left of this part? [Y/n] yes (--yes)" in text
    assert "after 3 places the predicted articulation spread is" in text
    s = read_session(path)
    assert len(s.complete_locations(validation=False)) == 10  # of 14
    assert len(s.complete_locations(validation=True)) == 2  # the proof is always taken
    assert sorted({p for p, _ in s.spat}) == [0, 1, 2, 5]  # 3 of 5 places, and the held-out one
    bench = json.loads(out.getvalue())["bench"]
    assert [x["what"] for x in bench["stopped_early"]] == [
        "held-out hole error", "articulation spread"]  # fmt: skip
    # 14 + 2 locations planned (the repeats at the first), 10 + 2 taken
    assert bench["estimate"]["placements"] == 16 and bench["actual"]["placements"] == 12
    steps = make_steps(plan_of(s))
    assert bench["actual"]["seconds"] == work_done(s, steps).seconds()
    assert bench["actual"]["seconds"] < bench["estimate"]["seconds"]
    before = len(s.log)
    code, text = run(["calibrate", "--emulate", "--yes", "--resume", str(path), "--no-solve",
                      "--target-hole-mm", "1", "--target-articulation-mm", "1"])  # fmt: skip
    assert code == 0, text[-3000:]
    assert len(read_session(path).log) == before and "skip the" not in text


def test_a_target_must_be_a_positive_length(tmp_path, capsys):
    for value in ("0", "-1", "nan", "inf"):
        argv = ["calibrate", "--emulate", "--yes", "--target-hole-mm", value,
                "--session", str(tmp_path / "s.jsonl")]  # fmt: skip
        assert main(argv) == 2
        assert "--target-hole-mm: expected a positive number of mm" in capsys.readouterr().err
