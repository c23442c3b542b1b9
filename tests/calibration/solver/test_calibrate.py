"""Solving simulated sessions: recovery, refusals, holdout, outliers, the command line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from session_helpers import copy_session

from idcmm.calibration.files import read_calibration
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import read_session
from idcmm.calibration.solver.calibrate import calibrate_session
from idcmm.calibration.solver.fit import FitOptions, Method
from idcmm.calibration.solver.heldout import articulation_spread, validation_errors
from idcmm.calibration.solver.report import format_table
from idcmm.daemon.cli import main

LM = FitOptions(method=Method.LM)


def test_default_method_reaches_the_noise_floor(noisy: dict[str, Path]) -> None:
    session, val = read_session(noisy["train"]), read_session(noisy["validate"])
    nominal = read_calibration(noisy["nominal"])
    cal = calibrate_session(session, nominal, validate=val)
    assert [s.method for s in cal.result.stages] == ["spsa", "lm"]
    a, b, _ = val.pairs()
    truth = read_calibration(noisy["truth"])
    floor = validation_errors(truth.to_vector(), a, b, 40.05, truth.beta_deg)["mean_mm"]
    assert cal.validation_before["mean_mm"] > 3 * floor
    assert cal.validation_after["mean_mm"] < 1.5 * floor  # 15 locations: a loose check
    assert cal.outliers == []
    assert set(cal.result.fixed) == {"a5", "d1", "d5", "e1", "hz", "D"}
    assert 0 < cal.result.predicted_distance_sd_mm < 0.05


def test_a_corrupted_insertion_is_flagged(noisy: dict[str, Path], tmp_path: Path) -> None:
    src = read_session(noisy["train"])

    def bump(loc: int, hole: int, q: np.ndarray) -> np.ndarray:
        return q + np.array([0.0, 0.25, 0.0, 0.0, 0.0]) if (loc, hole) == (7, 1) else q

    bad = copy_session(src, tmp_path / "bad.jsonl", edit=bump)
    cal = calibrate_session(bad, load_preset("paper-nominal"), LM)
    assert [o["location"] for o in cal.outliers] == [7]
    assert any("re-measure location 7" in w for w in cal.warnings)


def test_refusals_name_the_problem(noisy: dict[str, Path], tmp_path: Path) -> None:
    src = read_session(noisy["train"])
    nominal = load_preset("paper-nominal")
    half = copy_session(src, tmp_path / "half.jsonl", drop={(3, 1)})
    with pytest.raises(ValueError, match="location 3 has only hole 0"):
        calibrate_session(half, nominal)
    keep = {(0, 0), (0, 1)}
    one = copy_session(src, tmp_path / "one.jsonl", drop=set(src.insertions) - keep)
    with pytest.raises(ValueError, match="at least 2 complete"):
        calibrate_session(one, nominal)
    with pytest.raises(ValueError, match="outside the fixture bounds"):
        calibrate_session(src, nominal, hole_distance_mm=40.5)
    with pytest.raises(ValueError, match="`fix`"):
        calibrate_session(src, nominal, FitOptions(fix=("zz9",)))
    with pytest.raises(ValueError, match="`method`"):
        calibrate_session(src, nominal, FitOptions(method="newton"))


def test_holdout_never_trains_on_held_out_locations(noisy: dict[str, Path], tmp_path: Path) -> None:
    src = read_session(noisy["train"])
    nominal = load_preset("paper-nominal")
    a = calibrate_session(src, nominal, LM, holdout=6, seed=3)
    held = sorted({loc for _, loc in a.validation_locations})
    assert len(held) == 6 and not set(held) & set(a.training_locations)

    def wreck(loc: int, hole: int, q: np.ndarray) -> np.ndarray:
        return q + 3.0 if loc in held else q

    wrecked = copy_session(src, tmp_path / "wrecked.jsonl", edit=wreck)
    b = calibrate_session(wrecked, nominal, LM, holdout=6, seed=3)
    np.testing.assert_array_equal(a.result.x, b.result.x)  # training never saw them
    assert b.validation_after["mean_mm"] > 10 * a.validation_after["mean_mm"]


def solve(session: Path, nominal: Path, out: Path, *extra: str) -> int:
    """Run ``idcmmd calibrate solve`` in-process."""
    return main(
        ["calibrate", "solve", str(session), "--nominal", str(nominal), "--out", str(out), *extra]
    )


def test_command_line_writes_a_calibration_file(
    noisy: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cal.json"
    train, nominal = noisy["train"], noisy["nominal"]
    rc = solve(
        train, nominal, out, "--method", "lm", "--validate", str(noisy["validate"]), "--json"
    )
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    model = read_calibration(out)
    prov = model.provenance
    assert prov["method"] == "lm"
    assert prov["session"]["digest"] == read_session(train).digest
    assert prov["statistics"]["validation_after"]["mean_mm"] == pytest.approx(
        report["validation_after"]["mean_mm"]
    )
    assert report["parameters"]["e1"]["fixed"] is True
    assert solve(train, tmp_path / "none.json", tmp_path / "other.json") == 2
    assert "none.json" in capsys.readouterr().err
    rc = solve(
        train, nominal, tmp_path / "p.json", "--holdout", "5", "--paper", "--iterations", "50"
    )
    printed = capsys.readouterr()
    table = printed.out
    # The paper's SPSA in 50 iterations measures the held-out locations worse than the
    # nominal (0.15 mm -> 0.57 mm): reported, but refused and not written (issue 18;
    # this assertion was rc == 0 before a calibration had to beat the nominal).
    assert rc == 1 and "spsa (paper)" in table and "held-out" in table
    assert "not better than the nominal" in printed.err and not (tmp_path / "p.json").exists()
    assert "measure more training locations" in printed.err  # and what to measure again
    assert "re-measure held-out location" in printed.err
    png = tmp_path / "report.png"
    rc = solve(
        train, nominal, tmp_path / "q.json", "--method", "lm", "--holdout", "5", "--plot", str(png)
    )
    assert rc == 0 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_free_hole_distance_reports_the_scale_as_unobservable(noisy: dict[str, Path]) -> None:
    session = read_session(noisy["train"])
    cal = calibrate_session(
        session, load_preset("paper-nominal"), FitOptions(method=Method.LM, free_hole_distance=True)
    )
    summary = cal.summary()
    scale = [u for u in summary["unidentifiable"] if u["held"] == "D"]
    assert scale and "common scale" in scale[0]["reason"]
    assert "D" in cal.result.free  # estimated, but only through the prior and the bounds
    assert 39.80 <= cal.model.hole_distance_mm <= 40.20
    assert summary["scale_relative_singular_value"] < 1e-2


def test_parallel_joints_2_and_3_do_not_break_least_squares(noisy: dict[str, Path]) -> None:
    # The paper: a gradient method's Jacobian turns singular when consecutive axes are
    # parallel. Once the unidentifiable set is held, LM converges; the d2/d3
    # direction is named as numerically singular at the solution and the prior holds it.
    session = read_session(noisy["train"])
    cal = calibrate_session(
        session, load_preset("paper-nominal"), LM, validate=read_session(noisy["validate"])
    )
    assert cal.result.success
    names = [d["direction"] for d in cal.summary()["singular_at_solution"]]
    assert any("d2" in n and "d3" in n for n in names)
    assert cal.validation_after["mean_mm"] < 0.3 * cal.validation_before["mean_mm"]


# ------------------------------------------------------------ articulations, weights, stages
def test_a_session_without_articulations_holds_hz_and_says_so(noisy: dict[str, Path]) -> None:
    cal = calibrate_session(read_session(noisy["train"]), load_preset("paper-nominal"), LM)
    assert "hz" in cal.result.fixed and "hz" in cal.result.held_by_construction
    assert {"d1", "e1"} <= set(cal.result.held_by_construction)
    note = cal.summary()["tip_offset_along_stylus"]
    assert note["identified"] is False and "no articulations" in note["message"]
    table = format_table(cal)
    assert "hz held at nominal" in table and "no articulations" in table
    assert cal.model.tip_mm[2] == load_preset("paper-nominal").tip_mm[2]


def test_guided_session_reaches_the_true_arm_in_every_articulation(
    guided: dict[str, Path],
) -> None:
    truth = load_preset("paper-true")
    val = read_session(guided["validate"])
    cal = calibrate_session(
        read_session(guided["train"]), load_preset("paper-nominal"), validate=val
    )
    assert cal.result.success
    places = {p: q for p, (_, q) in val.spat_readings().items()}
    true_spread = articulation_spread(truth.to_vector(), places, truth.beta_deg)
    assert cal.articulation_before["max_mm"] > 10 * true_spread["max_mm"]
    assert cal.articulation_after["max_mm"] < 1.5 * true_spread["max_mm"]
    assert cal.summary()["tip_offset_along_stylus"]["uncertainty_mm"] < 0.1
    # each stage ends at or below the cost it started from, on one objective
    for stage in cal.result.stages:
        assert stage.cost_after <= stage.cost_before
        assert stage.settings["objective"] == cal.result.stages[-1].settings["objective"]


def test_noise_is_estimated_from_the_residuals_without_repeats(
    noisy: dict[str, Path], tmp_path: Path
) -> None:
    src = read_session(noisy["train"])
    bare = copy_session(src, tmp_path / "bare.jsonl", repeats=False)  # the same, no repeats
    cal = calibrate_session(bare, load_preset("paper-nominal"), LM)
    noise = cal.result.joint_noise
    assert noise["source"].startswith("estimated from the residuals")
    # the simulator's noise is 0.004 degrees on every joint
    assert all(0.002 < s < 0.006 for s in noise["joint_deg"])
    assert cal.result.success


def test_a_solve_that_does_not_converge_writes_nothing(
    noisy: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch
) -> None:
    from idcmm.calibration.solver import stages

    monkeypatch.setattr(stages, "LM_MAX_EVALUATIONS", 1)
    out = tmp_path / "cal.json"
    rc = solve(noisy["train"], noisy["nominal"], out, "--method", "lm")
    assert rc == 1 and not out.exists()
    assert "not written" in capsys.readouterr().err
    monkeypatch.setattr(stages, "LM_MAX_EVALUATIONS", 100)
    assert solve(noisy["train"], noisy["nominal"], out, "--method", "lm") == 0 and out.exists()
