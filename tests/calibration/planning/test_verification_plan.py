"""The verification plan: the working volume covered, articulations that really articulate."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from idcmm.calibration.fixture import Articulation
from idcmm.calibration.ik import readings_from_gamma
from idcmm.calibration.planning.articulations import _wrap_safe_subset
from idcmm.calibration.planning.verification import (
    LENGTH_HEIGHTS_MM,
    REACH_BANDS_MM,
    VerificationPlan,
    plan_verification,
)
from idcmm.calibration.presets import load_preset


@pytest.fixture(scope="module")
def truth():
    return load_preset("paper-true")


@pytest.fixture(scope="module")
def plan(truth) -> VerificationPlan:
    return plan_verification(truth, seed=4, locations=9, places=3, articulations=5)


def test_length_locations_cover_heights_bands_and_the_reach_limit(plan):
    assert len(plan.length) == 9
    heights = {p.height_mm for p in plan.length}
    assert heights == set(LENGTH_HEIGHTS_MM)
    radii = [float(np.hypot(*p.holes_mm.mean(axis=0)[:2])) for p in plan.length]
    for lo, hi in REACH_BANDS_MM:
        assert any(lo <= r <= hi for r in radii), (lo, hi, radii)
    assert max(radii) > 380.0  # near the reach limit
    assert [p.wrist_flipped for p in plan.length] == [bool(j % 2) for j in range(9)]
    for p in plan.length:
        assert np.linalg.norm(p.holes_mm[1] - p.holes_mm[0]) == pytest.approx(plan.hole_distance_mm)
        assert p.holes_mm[0][2] == pytest.approx(p.height_mm)
    yaws = sorted(p.yaw_deg % 180 for p in plan.length)
    assert yaws[-1] - yaws[0] > 60  # several orientations


def test_articulations_seat_the_tip_at_the_place_in_different_postures(plan, truth):
    assert len(plan.spat) == 3
    for place in plan.spat:
        gamma = np.array([a.gamma_deg for a in place.articulations])
        theta = readings_from_gamma(truth, gamma)
        tips, axes = truth.tip_and_axis(theta)
        np.testing.assert_allclose(tips, np.broadcast_to(place.point_mm, tips.shape), atol=1e-6)
        np.testing.assert_allclose(axes, [a.axis for a in place.articulations], atol=1e-9)
        # every pair of articulations differs by more than 5° of stylus direction
        cos = np.clip(axes @ axes.T, -1, 1)
        off = np.degrees(np.arccos(cos[np.triu_indices(len(axes), 1)]))
        assert off.min() > 5.0
        assert {a.wrist_flipped for a in place.articulations} == {True, False}
        assert all(a.tilt_deg <= 30.0 + 1e-6 for a in place.articulations)
        # no joint crosses its reading's wrap between articulations
        assert np.all(theta.max(axis=0) - theta.min(axis=0) < 180.0)


def test_plan_round_trips_through_json(plan):
    doc = json.loads(json.dumps(plan.to_json()))
    back = VerificationPlan.from_json(doc)
    assert back.seed == plan.seed and back.heights_mm == plan.heights_mm
    for a, b in zip(back.length, plan.length, strict=True):
        np.testing.assert_array_equal(a.holes_mm, b.holes_mm)
        assert a.wrist_flipped == b.wrist_flipped
    assert back.spat == plan.spat
    with pytest.raises(ValueError, match="format"):
        VerificationPlan.from_json({**doc, "format": "other/1"})
    with pytest.raises(ValueError, match="missing or malformed"):
        VerificationPlan.from_json({k: v for k, v in doc.items() if k != "spat"})


def test_same_seed_same_plan(truth):
    a = plan_verification(truth, seed=9, locations=2, places=1, articulations=3)
    b = plan_verification(truth, seed=9, locations=2, places=1, articulations=3)
    assert a.to_json() == b.to_json()


def test_articulation_words():
    vertical = Articulation((0.0, 0.0, -1.0), False, (0.0,) * 5)
    assert vertical.describe() == "stylus vertical, wrist normal"
    s = math.sin(math.radians(20))
    c = math.cos(math.radians(20))
    # the stylus points down and toward -x: its top leans toward +x (bearing 0°)
    tilted = Articulation((-s, 0.0, -c), True, (0.0,) * 5)
    assert tilted.tilt_deg == pytest.approx(20.0)
    assert tilted.describe() == "stylus tilted 20° leaning toward 0°, wrist turned over"


def test_wrap_safe_subset_keeps_one_side_of_every_wrap():
    theta = np.array(
        [
            [10.0, 0, 0, 0, 0],
            [350.0, 0, 0, 0, 0],  # across joint 1's wrap from the first
            [40.0, 0, 0, 0, 0],
            [300.0, 0, 0, 0, 0],
            [320.0, 0, 0, 0, 0],
        ]
    )
    flipped = np.array([False, False, True, True, False])
    assert _wrap_safe_subset(theta, 2, flipped) == [0, 2]  # both postures, from the first row
    assert _wrap_safe_subset(theta, 3, flipped) == [1, 3, 4]  # the only set of three
    assert _wrap_safe_subset(theta, 4, flipped) == [1, 3, 4]  # as many as fit
