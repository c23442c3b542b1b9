"""Solving simulated sessions: recovery, refusals, holdout, outliers, the command line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.files import read_calibration
from idcmm.calibration.model import INDEX_D, PARAMETER_NAMES, KinematicModel
from idcmm.calibration.planning.placements import plan_placements
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import Session, SessionWriter, read_session
from idcmm.calibration.simulation.experiment import simulate_preset
from idcmm.calibration.simulation.virtual_arm import VirtualArm
from idcmm.calibration.solver.cost import FixtureCost
from idcmm.calibration.solver.identify import PARAMETER_SCALES, analyse
from idcmm.calibration.solver.solve import (
    articulation_spread,
    calibrate_session,
    fit,
    validation_errors,
)
from idcmm.daemon.cli import main


@pytest.fixture(scope="module")
def noisy(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return simulate_preset(tmp_path_factory.mktemp("noisy"), seed=11)


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return simulate_preset(
        tmp_path_factory.mktemp("clean"), seed=4, noise_deg=0.0, heights_mm=(30.0, 90.0)
    )


def copy_session(src: Session, path: Path, edit=None, drop=()) -> Session:
    """Rewrite a session record by record, optionally editing readings."""
    fx = src.header.fixture
    with SessionWriter.create(
        path, hole_distance_mm=fx.hole_distance_mm, bounds_mm=fx.bounds_mm, arm=src.header.arm
    ) as w:
        for (loc, hole), rec in sorted(src.insertions.items()):
            if (loc, hole) in drop:
                continue
            q = np.array(rec.joint_deg)
            if edit is not None:
                q = edit(loc, hole, q)
            w.insertion(
                location=loc,
                hole=hole,
                joint_deg=q,
                joint_std_deg=rec.joint_std_deg,
                samples=rec.samples,
                validation=rec.validation,
            )
        for rec in src.repeats:
            w.insertion(
                location=rec.location,
                hole=rec.hole,
                joint_deg=rec.joint_deg,
                joint_std_deg=rec.joint_std_deg,
                samples=rec.samples,
                kind="repeat",
            )
    return read_session(path)


def test_noise_free_lm_recovers_every_identifiable_parameter(clean: dict[str, Path]) -> None:
    session = read_session(clean["train"])
    q0, q1, _ = session.pairs()
    truth, nominal = load_preset("paper-true"), load_preset("paper-nominal")
    res = fit(q0, q1, nominal, method="lm", prior_weight=0.0)
    assert res.success
    err = (res.x - truth.to_vector()) / PARAMETER_SCALES
    # what is left must lie in the unidentifiable directions, found at the truth:
    # the five exact ones, and those below 1e-8 of the largest singular value, which
    # double precision and the simulator's IK tolerance (1e-9 mm) cannot resolve
    jac = FixtureCost.build(q0, q1).residuals_and_jacobian(truth.to_vector(), structural=True)[1]
    free = [i for i in range(29) if i != INDEX_D]
    scaled = jac[:, free] * PARAMETER_SCALES[free]
    _, s, vt = np.linalg.svd(scaled, full_matrices=False)
    assert np.sum(s / s[0] < 1e-12) == len(analyse(jac, free).to_fix) == 5
    null = vt[s / s[0] < 1e-8]
    assert null.shape[0] <= 6
    e = err[free]
    identifiable_part = e - null.T @ (null @ e)
    assert np.abs(identifiable_part).max() < 1e-6
    # and directly on unknowns that take no part in those directions
    for name in ("alpha2", "d4", "e4", "f2", "a2"):
        assert abs(e[free.index(PARAMETER_NAMES.index(name))]) < 1e-6, name


def test_tuned_spsa_gets_within_its_stated_tolerance(clean: dict[str, Path]) -> None:
    # stated tolerance: in 700 iterations tuned SPSA alone removes at least 40 % of
    # the nominal's validation error and 3/4 of the cost (it does not reach the
    # floor; the least-squares stage does)
    session = read_session(clean["train"])
    cal = calibrate_session(
        session,
        load_preset("paper-nominal"),
        method="spsa",
        tuned=True,
        validate=read_session(clean["validate"]),
    )
    assert cal.validation_after["mean_mm"] < 0.6 * cal.validation_before["mean_mm"]
    assert cal.result.stages[0].cost_after < 0.25 * cal.result.stages[0].cost_before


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
    cal = calibrate_session(bad, load_preset("paper-nominal"), method="lm")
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
        calibrate_session(src, nominal, fix=["zz9"])
    with pytest.raises(ValueError, match="`method`"):
        calibrate_session(src, nominal, method="newton")


def test_holdout_never_trains_on_held_out_locations(noisy: dict[str, Path], tmp_path: Path) -> None:
    src = read_session(noisy["train"])
    nominal = load_preset("paper-nominal")
    a = calibrate_session(src, nominal, method="lm", holdout=6, seed=3)
    held = sorted({loc for _, loc in a.validation_locations})
    assert len(held) == 6 and not set(held) & set(a.training_locations)

    def wreck(loc: int, hole: int, q: np.ndarray) -> np.ndarray:
        return q + 3.0 if loc in held else q

    wrecked = copy_session(src, tmp_path / "wrecked.jsonl", edit=wreck)
    b = calibrate_session(wrecked, nominal, method="lm", holdout=6, seed=3)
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
    assert solve(train, tmp_path / "none.json", out) == 2
    assert "none.json" in capsys.readouterr().err
    rc = solve(
        train, nominal, tmp_path / "p.json", "--holdout", "5", "--paper", "--iterations", "50"
    )
    table = capsys.readouterr().out
    assert rc == 0 and "spsa (paper)" in table and "held-out" in table
    png = tmp_path / "report.png"
    rc = solve(
        train, nominal, tmp_path / "q.json", "--method", "lm", "--holdout", "5", "--plot", str(png)
    )
    assert rc == 0 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_free_hole_distance_reports_the_scale_as_unobservable(noisy: dict[str, Path]) -> None:
    session = read_session(noisy["train"])
    cal = calibrate_session(
        session, load_preset("paper-nominal"), method="lm", free_hole_distance=True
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
        session, load_preset("paper-nominal"), method="lm", validate=read_session(noisy["validate"])
    )
    assert cal.result.success
    names = [d["direction"] for d in cal.summary()["singular_at_solution"]]
    assert any("d2" in n and "d3" in n for n in names)
    assert cal.validation_after["mean_mm"] < 0.3 * cal.validation_before["mean_mm"]


def test_whitening_turns_the_propagated_covariance_into_the_identity(
    noisy: dict[str, Path],
) -> None:
    from idcmm.calibration.solver.solve import TermNoise

    session = read_session(noisy["train"])
    x = load_preset("paper-nominal").to_vector()
    noise = TermNoise.from_repeats(x, *session.repeat_pairs(), (0.0,) * 5)
    assert noise is not None and noise.joint_deg is not None
    # the simulator's per-insertion joint noise is 0.004 deg; 16 repeats estimate it
    assert all(0.002 < s < 0.007 for s in noise.joint_deg)
    q0, q1, _ = session.pairs()
    cost = FixtureCost.build(q0[:5], q1[:5])
    w = noise.whitening(cost, x)
    g = cost.reading_jacobian(x) * np.tile(noise.joint_deg, 2)
    cov = g @ np.transpose(g, (0, 2, 1))
    white = w @ cov @ np.transpose(w, (0, 2, 1))
    for k in range(5):
        kept = np.any(w[k] != 0, axis=1)
        assert kept.sum() == 3  # distance and the two cross components across the axis
        np.testing.assert_allclose(white[k][np.ix_(kept, kept)], np.eye(3), atol=1e-6)


# ------------------------------------------------------------ articulations, weights, stages
@pytest.fixture(scope="module")
def guided(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return simulate_preset(tmp_path_factory.mktemp("guided"), seed=31, design="guided")


def test_a_session_without_articulations_holds_hz_and_says_so(noisy: dict[str, Path]) -> None:
    from idcmm.calibration.solver.report import format_table

    cal = calibrate_session(read_session(noisy["train"]), load_preset("paper-nominal"), method="lm")
    assert "hz" in cal.result.fixed and "hz" in cal.result.held_by_construction
    assert {"d1", "e1"} <= set(cal.result.held_by_construction)
    note = cal.summary()["tip_offset_along_stylus"]
    assert note["identified"] is False and "no articulations" in note["message"]
    table = format_table(cal)
    assert "hz held at nominal" in table and "no articulations" in table
    assert cal.model.tip_mm[2] == load_preset("paper-nominal").tip_mm[2]


def test_articulations_make_hz_identifiable() -> None:
    # Another true arm: the paper's, its stylus 0.5 mm longer, and a5, d5 (which
    # duplicate hx, hy and are held) at their nominal values so that the truth is
    # one of the models the solve can express. Noise-free, no prior: least squares
    # must land on its hz, which the hole pairs alone never see.
    from idcmm.calibration.planning.articulations import plan_cone_seats

    nominal = load_preset("paper-nominal")
    x = load_preset("paper-true").to_vector()
    for name in ("a5", "d5"):
        x[PARAMETER_NAMES.index(name)] = nominal.to_vector()[PARAMETER_NAMES.index(name)]
    x[PARAMETER_NAMES.index("hz")] += 0.5
    truth = KinematicModel.from_vector(x)
    rng = np.random.default_rng(8)
    arm = VirtualArm(truth, noise_deg=0.0)
    placements = plan_placements(
        30, rng, heights_mm=(30.0, 80.0), wrist_flip="alternate", true_model=truth
    )
    q0, q1 = arm.insert(placements, noise=False)
    seats = plan_cone_seats(truth, places=4, articulations=8, seed=2)
    spat = {
        k: arm.readings(np.array([a.gamma_deg for a in p.articulations]), noise=False)
        for k, p in enumerate(seats)
    }
    holes_only = fit(q0, q1, nominal, method="lm", prior_weight=0.0)
    assert "hz" in holes_only.fixed
    res = fit(q0, q1, nominal, spat=spat, method="lm", prior_weight=0.0)
    assert res.success and "hz" in res.free and "hz" not in res.held_by_construction
    assert res.x[PARAMETER_NAMES.index("hz")] == pytest.approx(truth.tip_mm[2], abs=1e-6)
    assert nominal.tip_mm[2] == pytest.approx(truth.tip_mm[2] - 0.5)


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


def test_spsa_alone_reaches_the_floor_and_keeps_its_best(guided: dict[str, Path]) -> None:
    from idcmm.calibration.solver.solve import run_spsa_whitened

    truth = load_preset("paper-true")
    val = read_session(guided["validate"])
    session = read_session(guided["train"])
    cal = calibrate_session(session, load_preset("paper-nominal"), method="spsa", validate=val)
    q0, q1, _ = val.pairs()
    floor = validation_errors(truth.to_vector(), q0, q1, 40.05, truth.beta_deg)["mean_mm"]
    assert cal.validation_after["mean_mm"] < 1.5 * floor
    # a gain far too large for the problem: the run diverges, the result does not
    problem = _problem_of(session)
    res = run_spsa_whitened(problem, problem.x_nominal, iterations=40, gains={"first_gain": 5.0})
    assert max(res.history) > problem.cost(problem.x_nominal)  # it did go astray
    assert res.fun <= problem.cost(problem.x_nominal)


def _problem_of(session: Session):
    from idcmm.calibration.solver.articulation import ArticulationCost
    from idcmm.calibration.solver.solve import TermNoise, _weighted_problem, choose_free

    nominal = load_preset("paper-nominal")
    x = nominal.to_vector()
    q0, q1, _ = session.pairs()
    cost = FixtureCost.build(q0, q1)
    arts = ArticulationCost.build({p: q for p, (_, q) in session.spat_readings().items()})
    free, _, _ = choose_free(cost, x, arts=arts)
    noise = TermNoise.from_repeats(x, *session.repeat_pairs(), nominal.beta_deg)
    return _weighted_problem(cost, arts, x, free, noise, 1.0)[0]


def test_noise_is_estimated_from_the_residuals_without_repeats(
    noisy: dict[str, Path], tmp_path: Path
) -> None:
    src = read_session(noisy["train"])
    bare = tmp_path / "bare.jsonl"
    fx = src.header.fixture
    with SessionWriter.create(
        bare, hole_distance_mm=fx.hole_distance_mm, bounds_mm=fx.bounds_mm
    ) as w:
        for (loc, hole), rec in sorted(src.insertions.items()):
            w.insertion(
                location=loc,
                hole=hole,
                joint_deg=rec.joint_deg,
                joint_std_deg=rec.joint_std_deg,
                samples=rec.samples,
            )
    cal = calibrate_session(read_session(bare), load_preset("paper-nominal"), method="lm")
    noise = cal.result.joint_noise
    assert noise["source"].startswith("estimated from the residuals")
    # the simulator's noise is 0.004 degrees on every joint
    assert all(0.002 < s < 0.006 for s in noise["joint_deg"])
    assert cal.result.success


def test_a_solve_that_does_not_converge_writes_nothing(
    noisy: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch
) -> None:
    from idcmm.calibration.solver import solve as solve_module

    monkeypatch.setattr(solve_module, "LM_MAX_EVALUATIONS", 1)
    out = tmp_path / "cal.json"
    rc = solve(noisy["train"], noisy["nominal"], out, "--method", "lm")
    assert rc == 1 and not out.exists()
    assert "not written" in capsys.readouterr().err
    monkeypatch.setattr(solve_module, "LM_MAX_EVALUATIONS", 100)
    assert solve(noisy["train"], noisy["nominal"], out, "--method", "lm") == 0 and out.exists()
