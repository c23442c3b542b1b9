"""The robust solve: planted mistakes named and left out, inconsistent or blind designs refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2
from session_helpers import copy_session

from idcmm.calibration.files import read_calibration
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import Session, read_session
from idcmm.calibration.simulation.mistakes import (
    MistakeKind,
    choose_mistakes,
    plant_mistakes,
    without_mistakes,
)
from idcmm.calibration.solver.calibrate import DesignRefused, calibrate_session, minimum_locations
from idcmm.calibration.solver.fit import FitOptions, Method
from idcmm.calibration.solver.robust import chi2_band
from idcmm.daemon.cli import main

LM = FitOptions(method=Method.LM)


def solve(session: Path, nominal: Path, out: Path, *extra: str) -> int:
    return main(
        ["calibrate", "solve", str(session), "--nominal", str(nominal), "--out", str(out), *extra]
    )


def with_counts(src: Session, path: Path, counts: list[int] | None) -> Session:
    """``src`` copied to ``path`` with its header's counts per revolution replaced."""
    copy_session(src, path)
    lines = path.read_text().splitlines()
    head = json.loads(lines[0])
    head.pop("counts_per_rev", None)
    if counts is not None:
        head["counts_per_rev"] = counts
    path.write_text("\n".join([json.dumps(head), *lines[1:]]) + "\n")
    return read_session(path)


def test_chi2_band_holds_a_consistent_fit_with_three_sigma_margin() -> None:
    # independent: the exact χ² quantiles lie inside the band, at every size
    for dof in (20, 100, 1000):
        lo, hi = chi2_band(dof)
        assert lo < chi2.ppf(0.01, dof) < dof < chi2.ppf(0.99, dof) < hi
    # a repeatability from few repeats widens it
    assert chi2_band(100, estimated_share=0.8, noise_dof=10)[1] > chi2_band(100)[1]


def test_planted_mistakes_are_named_left_out_and_cost_nothing(
    guided: dict[str, Path], tmp_path: Path
) -> None:
    src = read_session(guided["train"])
    val = read_session(guided["validate"])
    truth, nominal = read_calibration(guided["truth"]), load_preset("paper-nominal")
    rng = np.random.default_rng(5)
    planted = choose_mistakes(src, truth, rng)
    kinds = [m.kind for m in planted]
    assert [kinds.count(k) for k in MistakeKind] == [1, 3, 1]
    bad = plant_mistakes(src, tmp_path / "bad.jsonl", truth, planted, rng)
    cal = calibrate_session(bad, nominal, validate=val)
    named = {("pair", o["location"]) for o in cal.outliers if o["kind"] == "hole pair"}
    named |= {
        ("art", (o["place"], o["articulation"]))
        for o in cal.outliers
        if o["kind"] == "articulation"
    }
    want = {
        ("art", (m.where, m.which)) if m.is_articulation else ("pair", m.where) for m in planted
    }
    assert named == want
    assert all(o["excluded"] and "--resume" in o["command"] for o in cal.outliers)
    art = next(o for o in cal.outliers if o["kind"] == "articulation")
    assert f"--remeasure-articulation {art['place']}:{art['articulation']}" in art["command"]
    assert cal.refusal() is None, cal.refusal()
    # the best an exclusion can do: the same session without the spoilt records
    clean = calibrate_session(without_mistakes(bad, tmp_path / "c.jsonl", planted), nominal,
                              validate=val)  # fmt: skip
    assert cal.validation_after["mean_mm"] < 1.02 * clean.validation_after["mean_mm"]
    assert cal.articulation_after["max_mm"] < 1.03 * clean.articulation_after["max_mm"]
    # kept in, the same mistakes ruin it: what the screen saves
    assert cal.validation_after["mean_mm"] < 0.5 * cal.validation_before["mean_mm"]


def test_three_locations_without_repeats_are_refused_before_solving(
    noisy: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = read_session(noisy["train"])
    keep = {(loc, h) for loc in (0, 1, 2) for h in (0, 1)}
    small = copy_session(src, tmp_path / "3.jsonl", drop=set(src.insertions) - keep, repeats=False)
    with pytest.raises(DesignRefused, match="degrees of freedom") as refused:
        calibrate_session(small, load_preset("paper-nominal"), LM)
    # what a planner is told before measuring is what the solve counts after
    assert f"measure at least {minimum_locations()} locations" in str(refused.value)
    assert minimum_locations() == 8  # 23 parameters a holes-only fixture can see, + 1 dof
    assert minimum_locations(4, 8) == 2  # 96 articulation equations carry the design
    out = tmp_path / "cal.json"
    assert solve(tmp_path / "3.jsonl", noisy["nominal"], out) == 1
    err = capsys.readouterr().err
    assert "measure at least" in err and "not written" in err and not out.exists()


def test_readings_noisier_than_the_repeats_say_are_refused(
    noisy: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = read_session(noisy["train"])
    gen = np.random.default_rng(2)

    def shake(loc: int, hole: int, q: np.ndarray) -> np.ndarray:  # 5× the repeats' scatter
        return q + gen.normal(0.0, 0.02, q.shape)

    shaken = copy_session(src, tmp_path / "shaken.jsonl", edit=shake)
    cal = calibrate_session(shaken, load_preset("paper-nominal"), LM)
    assert cal.verdict is not None and not cal.verdict.consistency.consistent
    assert "above" in (cal.refusal() or "")
    out = tmp_path / "cal.json"
    assert solve(tmp_path / "shaken.jsonl", noisy["nominal"], out, "--method", "lm") == 1
    assert "is refused" in capsys.readouterr().err and not out.exists()


def test_a_low_chi2_refuses_only_when_the_header_states_the_counts(
    noisy: dict[str, Path], tmp_path: Path
) -> None:
    # continuous readings of 0.004° noise, but a header that claims a 3DX's coarse
    # encoders: the model's noise is too large, so the χ² falls below its band
    src = read_session(noisy["train"])
    nominal = load_preset("paper-nominal")
    stated = with_counts(src, tmp_path / "stated.jsonl", [16384, 16384, 8192, 4096, 4096])
    cal = calibrate_session(stated, nominal, LM)
    assert "below" in (cal.refusal() or "") and "counts per revolution" in (cal.refusal() or "")
    assumed = with_counts(src, tmp_path / "assumed.jsonl", None)
    cal = calibrate_session(assumed, nominal, LM)
    assert cal.refusal() is None
    assert any("below" in w and "assumed" in w for w in cal.warnings)
