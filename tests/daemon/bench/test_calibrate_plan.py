"""The placement plan: greedy D-optimal picks, condition numbers, reproducibility."""

from __future__ import annotations

import json

import numpy as np
import pytest

from idcmm.calibration.fixture import describe_placement
from idcmm.calibration.model import PARAMETER_NAMES
from idcmm.calibration.planning.design import (
    Plan,
    condition_number,
    greedy_order,
    location_jacobians,
    make_plan,
)
from idcmm.calibration.planning.placements import plan_placements
from idcmm.calibration.presets import load_preset
from idcmm.calibration.simulation.virtual_arm import VirtualArm
from idcmm.calibration.solver.identify import PARAMETER_SCALES


@pytest.fixture(scope="module")
def nominal():
    return load_preset("paper-nominal")


@pytest.fixture(scope="module")
def plan(nominal):
    return make_plan(nominal, locations=20, validation=5, seed=7, pool=120)


def test_greedy_pick_is_the_brute_force_best():
    """Each pick maximises det(A + JᵀJ), checked by evaluating every candidate directly."""
    rng = np.random.default_rng(3)
    names = ("a1", "a2", "d4", "e2", "f3", "hx")
    blocks = np.zeros((30, 5, 29))
    idx = [PARAMETER_NAMES.index(n) for n in names]
    blocks[:, :, idx] = rng.normal(size=(30, 5, len(names)))
    order = greedy_order(blocks, names, 4)
    scaled = blocks[:, :, idx] * PARAMETER_SCALES[idx]
    trace = np.einsum("nij,nij->", scaled, scaled) / (30 * len(names))
    info = 1e-6 * trace * np.eye(len(names))
    for pick in order:
        dets = [
            np.linalg.slogdet(info + scaled[c].T @ scaled[c])[1]
            if c not in order[: order.index(pick)]
            else -np.inf
            for c in range(30)
        ]
        assert pick == int(np.argmax(dets))
        info = info + scaled[pick].T @ scaled[pick]
    assert len(set(order)) == 4


def test_condition_number_matches_numpy_and_is_infinite_when_underdetermined():
    rng = np.random.default_rng(0)
    names = ("a1", "alpha2", "f2")
    blocks = np.zeros((4, 5, 29))
    idx = [PARAMETER_NAMES.index(n) for n in names]
    blocks[:, :, idx] = rng.normal(size=(4, 5, 3))
    want = np.linalg.cond((blocks[:, :, idx] * PARAMETER_SCALES[idx]).reshape(-1, 3))
    assert condition_number(blocks, names) == pytest.approx(want, rel=1e-12)
    # two identical columns: no set of rows tells them apart
    blocks[:, :, idx[1]] = (
        blocks[:, :, idx[0]] / PARAMETER_SCALES[idx[1]] * PARAMETER_SCALES[idx[0]]
    )
    assert condition_number(blocks, names) == float("inf")
    assert condition_number(blocks[:0], names) == float("inf")


def test_plan_spreads_over_heights_and_wrist_postures(plan):
    train = plan.training
    assert len(train) == 20 and len(plan.validation) == 5
    heights = {p.placement.height_mm for p in train}
    assert heights == {30.0, 80.0}
    assert 0 < sum(p.placement.wrist_flipped for p in train) < 20
    assert [p.location for p in plan.locations] == list(range(25))
    assert all(p.validation for p in plan.validation)
    # the rigid-motion directions are never counted as identifiable
    assert "e1" not in plan.identifiable and "d1" not in plan.identifiable
    # conditioning: infinite at first, finite once enough locations are in
    assert plan.predicted_condition[0] == float("inf")
    assert np.isfinite(plan.predicted_condition[-1])


def test_two_heights_and_turned_wrist_condition_better_than_one_plate(nominal, plan):
    """The issue's claim: one plate and one wrist posture identify the arm far worse."""
    one = plan_placements(60, np.random.default_rng(1), heights_mm=(30.0,), true_model=nominal)
    q0, q1 = VirtualArm(nominal, noise_deg=0.0).insert(one, noise=False)
    flat = condition_number(location_jacobians(nominal, q0, q1), plan.identifiable)
    mixed = [p.placement for p in plan.training]
    q0, q1 = VirtualArm(nominal, noise_deg=0.0).insert(mixed, noise=False)
    good = condition_number(location_jacobians(nominal, q0, q1), plan.identifiable)
    assert good * 10 < flat


def test_same_seed_same_plan_and_json_round_trip(nominal, plan):
    again = make_plan(nominal, locations=20, validation=5, seed=7, pool=120)
    assert json.dumps(again.to_json()) == json.dumps(plan.to_json())
    back = Plan.from_json(json.loads(json.dumps(plan.to_json())))
    assert back.to_json() == plan.to_json()
    other = make_plan(nominal, locations=20, validation=5, seed=8, pool=120)
    assert other.to_json() != plan.to_json()


def test_plan_from_bad_json_names_the_problem(plan):
    doc = plan.to_json()
    del doc["locations"][0]["holes_mm"]
    with pytest.raises(ValueError, match="holes_mm"):
        Plan.from_json(doc)
    doc = plan.to_json()
    doc["identifiable"] = ["a1", "zz"]
    with pytest.raises(ValueError, match="zz"):
        Plan.from_json(doc)


def test_describe_placement_in_words(plan):
    text = describe_placement(plan.training[0].placement, plate_mm=30.0)
    assert "mm from the base axis" in text and "wrist" in text
    spacer = next(p for p in plan.training if p.placement.height_mm == 80.0)
    assert "50 mm spacer block" in describe_placement(spacer.placement, plate_mm=30.0)
