"""Fitting paired insertions and articulations: recovery, identifiability, weights, SPSA."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.model import INDEX_D, PARAMETER_NAMES, KinematicModel
from idcmm.calibration.planning.placements import plan_placements
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import Session, read_session
from idcmm.calibration.simulation.virtual_arm import VirtualArm
from idcmm.calibration.solver.articulation import ArticulationCost
from idcmm.calibration.solver.calibrate import calibrate_session
from idcmm.calibration.solver.cost import FixtureCost
from idcmm.calibration.solver.estimate import weighted_problem
from idcmm.calibration.solver.fit import FitOptions, Method, choose_free, fit
from idcmm.calibration.solver.heldout import validation_errors
from idcmm.calibration.solver.identify import PARAMETER_SCALES, analyse
from idcmm.calibration.solver.noise import noise_from_session
from idcmm.calibration.solver.stages import run_spsa_whitened
from idcmm.calibration.solver.weighted import Problem


def test_noise_free_lm_recovers_every_identifiable_parameter(clean: dict[str, Path]) -> None:
    session = read_session(clean["train"])
    q0, q1, _ = session.pairs()
    truth, nominal = load_preset("paper-true"), load_preset("paper-nominal")
    res = fit(q0, q1, nominal, options=FitOptions(method=Method.LM, prior_weight=0.0))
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
        FitOptions(method=Method.TUNED),
        validate=read_session(clean["validate"]),
    )
    assert cal.validation_after["mean_mm"] < 0.6 * cal.validation_before["mean_mm"]
    assert cal.result.stages[0].cost_after < 0.25 * cal.result.stages[0].cost_before


def test_whitening_turns_the_propagated_covariance_into_the_identity(
    noisy: dict[str, Path],
) -> None:
    session = read_session(noisy["train"])
    x = load_preset("paper-nominal").to_vector()
    noise, _ = noise_from_session(session)
    assert noise.repeatability_measured
    # the simulator's per-insertion joint noise is 0.004 deg; 16 repeats estimate it
    assert all(0.002 < s < 0.007 for s in noise.joint_sd_deg())
    q0, q1, _ = session.pairs()
    cost = FixtureCost.build(q0[:5], q1[:5])
    w = Problem.build(cost, None, x, x, [0], noise).w_holes
    # the covariance by finite differences of the terms, independent of reading_jacobian
    g = np.empty((5, 5, 10))
    h = 1e-6
    for j in range(10):
        d = np.zeros(10)
        d[j] = h
        up = FixtureCost.build(q0[:5] + d[:5], q1[:5] + d[5:]).terms(x)
        down = FixtureCost.build(q0[:5] - d[:5], q1[:5] - d[5:]).terms(x)
        g[:, :, j] = (up - down) / (2 * h)
    g = g * np.tile(noise.joint_sd_deg(), 2)
    cov = g @ np.transpose(g, (0, 2, 1))
    cov[:, 0, 0] += 2 * noise.seating_hole_mm**2  # the two balls' seating, on the distance
    white = w @ cov @ np.transpose(w, (0, 2, 1))
    for k in range(5):
        kept = np.any(w[k] != 0, axis=1)
        assert kept.sum() == 3  # distance and the two cross components across the axis
        np.testing.assert_allclose(white[k][np.ix_(kept, kept)], np.eye(3), atol=1e-6)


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
    lm = FitOptions(method=Method.LM, prior_weight=0.0)
    holes_only = fit(q0, q1, nominal, options=lm)
    assert "hz" in holes_only.fixed
    res = fit(q0, q1, nominal, spat=spat, options=lm)
    assert res.success and "hz" in res.free and "hz" not in res.held_by_construction
    assert res.x[PARAMETER_NAMES.index("hz")] == pytest.approx(truth.tip_mm[2], abs=1e-6)
    assert nominal.tip_mm[2] == pytest.approx(truth.tip_mm[2] - 0.5)


def test_spsa_alone_reaches_the_floor_and_keeps_its_best(guided: dict[str, Path]) -> None:
    truth = load_preset("paper-true")
    val = read_session(guided["validate"])
    session = read_session(guided["train"])
    spsa = FitOptions(method=Method.SPSA)
    cal = calibrate_session(session, load_preset("paper-nominal"), spsa, validate=val)
    q0, q1, _ = val.pairs()
    floor = validation_errors(truth.to_vector(), q0, q1, 40.05, truth.beta_deg)["mean_mm"]
    assert cal.validation_after["mean_mm"] < 1.5 * floor
    # a gain far too large for the problem: the run diverges, the result does not
    problem = _problem_of(session)
    res = run_spsa_whitened(problem, problem.x_nominal, iterations=40, gains={"first_gain": 5.0})
    assert max(res.history) > problem.cost(problem.x_nominal)  # it did go astray
    assert res.fun <= problem.cost(problem.x_nominal)


def _problem_of(session: Session):
    nominal = load_preset("paper-nominal")
    x = nominal.to_vector()
    q0, q1, _ = session.pairs()
    cost = FixtureCost.build(q0, q1)
    arts = ArticulationCost.build({p: q for p, (_, q) in session.spat_readings().items()})
    free, _, _ = choose_free(cost, x, arts=arts)
    noise, _ = noise_from_session(session)
    return weighted_problem(cost, arts, x, free, noise, 1.0)[0]
