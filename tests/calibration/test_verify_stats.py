"""The verification statistics against hand-worked values and independent derivations."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from idcmm.calibration.decision import DecisionRule
from idcmm.calibration.model import SLICE_A, SLICE_D, SLICE_TIP, KinematicModel
from idcmm.calibration.planning.placements import plan_placements
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import SessionWriter, read_session
from idcmm.calibration.simulation.virtual_arm import VirtualArm
from idcmm.calibration.verify import (
    length_statistics,
    length_test,
    spat_statistics,
    spat_test,
    verify_session,
)
from idcmm.calibration.verify_report import format_report

SIMPLE = DecisionRule.SIMPLE

D = 40.05


@pytest.fixture(scope="module")
def truth() -> KinematicModel:
    return load_preset("paper-true")


@pytest.fixture(scope="module")
def readings(truth):
    """Noise-free readings: 6 cuboid placements and 2 articulation places of 4 poses."""
    rng = np.random.default_rng(11)
    arm = VirtualArm(truth, noise_deg=0.0)
    placements = plan_placements(6, rng, heights_mm=(30.0, 80.0), wrist_flip="alternate")
    q0, q1 = arm.insert(placements, noise=False)
    spat = {
        0: arm.articulations([260.0, 120.0, 30.0], 4, max_tilt_deg=20.0, noise=False),
        1: arm.articulations([330.0, -150.0, 80.0], 4, max_tilt_deg=20.0, noise=False),
    }
    return q0, q1, spat


def scaled(model: KinematicModel, s: float) -> KinematicModel:
    """Every length of the chain (a, d, tip) times ``s``: the whole arm scaled about its base."""
    x = model.to_vector()
    for sl in (SLICE_A, SLICE_D, SLICE_TIP):
        x[sl] *= s
    return KinematicModel.from_vector(x, beta_deg=model.beta_deg)


def longer_stylus(model: KinematicModel, dz: float) -> KinematicModel:
    x = model.to_vector()
    x[SLICE_TIP.stop - 1] += dz  # hz: along the stylus axis
    return KinematicModel.from_vector(x, beta_deg=model.beta_deg)


# ------------------------------------------------------------------------ length
def test_length_statistics_hand_worked():
    r = length_statistics(
        [40.10, 40.00, 40.05, 40.25], D, locations=[3, 5, 7, 9], mpe_mm=0.2, rule=SIMPLE
    )
    np.testing.assert_allclose(r.errors_mm, [0.05, -0.05, 0.0, 0.20], atol=1e-12)
    assert r.max_abs_mm == pytest.approx(0.20)
    assert r.mean_mm == pytest.approx(0.05)
    # deviations from the mean 0, -0.1, -0.05, 0.15: squares sum 0.035 over 3 degrees of freedom
    assert r.std_mm == pytest.approx(math.sqrt(0.035 / 3))
    assert r.passed is True  # 0.20 is within an MPE of 0.2
    assert length_statistics([40.10, 40.26], D, mpe_mm=0.2, rule=SIMPLE).passed is False
    assert length_statistics([40.10], D).passed is None
    assert length_statistics([40.10], D).std_mm == 0.0
    doc = r.to_json()
    assert [row["location"] for row in doc["locations"]] == [3, 5, 7, 9]
    assert doc["locations"][3]["error_mm"] == pytest.approx(0.2)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"measured_mm": []}, "at least one"),
        ({"measured_mm": [40.0, float("nan")]}, "finite"),
        ({"measured_mm": [40.0, 40.1], "locations": [1]}, "1 entries for 2"),
        ({"measured_mm": [40.0], "mpe_mm": 0.0}, "MPE must be positive"),
    ],
)
def test_length_statistics_refuses_bad_input(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        length_statistics(certified_mm=D, **kwargs)


def test_length_test_true_model_is_exact_and_a_scaled_arm_scales_the_length(truth, readings):
    q0, q1, _ = readings
    exact = length_test(truth, q0, q1, D)
    assert exact.max_abs_mm < 1e-8
    # Scaling every length of the chain scales every tip about the base: |p0 - p1| = s·D.
    s = 1.001
    r = length_test(scaled(truth, s), q0, q1, D)
    np.testing.assert_allclose(r.errors_mm, (s - 1.0) * D, atol=1e-8)
    # A longer stylus moves both tips along the same (parallel) axis: the length is blind to it.
    assert length_test(longer_stylus(truth, 0.5), q0, q1, D).max_abs_mm < 1e-8


# -------------------------------------------------------------------------- SPAT
def test_spat_statistics_hand_worked():
    c = np.array([100.0, 50.0, 30.0])
    square = c + np.array([[1, 1, 0], [1, -1, 0], [-1, 1, 0], [-1, -1, 0]], dtype=float)
    pair = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    r = spat_statistics({0: square, 4: pair}, mpe_mm=1.5, rule=SIMPLE)
    p0, p4 = r.places
    np.testing.assert_allclose(p0.centre_mm, c)
    np.testing.assert_allclose(p0.deviations_mm, [math.sqrt(2)] * 4)
    assert p0.two_sigma_mm == pytest.approx(2 * math.sqrt(4 * 2 / 3))
    np.testing.assert_allclose(p4.deviations_mm, [1.5, 1.5])
    assert p4.place == 4 and p4.max_mm == pytest.approx(1.5)
    assert r.max_mm == pytest.approx(1.5)
    # pooled: (4·2 + 2·2.25) / ((4 - 1) + (2 - 1)) = 12.5 / 4
    assert r.two_sigma_mm == pytest.approx(2 * math.sqrt(12.5 / 4))
    assert r.n == 6
    assert p0.span_mm == pytest.approx(2 * math.sqrt(2))  # the square's diagonal
    assert p4.span_mm == pytest.approx(3.0)
    assert r.span_mm == pytest.approx(3.0)
    assert r.passed is True
    assert spat_statistics({0: pair}, mpe_mm=1.49, rule=SIMPLE).passed is False


def test_spat_statistics_refuses_bad_input():
    with pytest.raises(ValueError, match="at least one place"):
        spat_statistics({})
    with pytest.raises(ValueError, match="place 2: need at least 2"):
        spat_statistics({2: [[0.0, 0.0, 0.0]]})
    with pytest.raises(ValueError, match="3 articulation ids for 2"):
        spat_statistics({0: np.zeros((2, 3))}, articulations={0: [0, 1, 2]})


def test_spat_test_true_model_is_exact_and_a_longer_stylus_shows(truth, readings):
    _, _, spat = readings
    assert spat_test(truth, spat).max_mm < 1e-8
    # A stylus dz longer puts each tip dz further along its own axis z_i: δ_i = dz·|z_i - mean z|.
    dz = 0.4
    r = spat_test(longer_stylus(truth, dz), spat)
    for place, q in spat.items():
        _, z = truth.tip_and_axis(q)
        expected = dz * np.linalg.norm(z - z.mean(axis=0), axis=1)
        assert expected.max() > 0.05  # the articulations really tilt the stylus
        np.testing.assert_allclose(r.places[place].deviations_mm, expected, atol=1e-8)


# ------------------------------------------------------------ session, comparison
def test_verify_session_compares_models_from_one_set_of_readings(tmp_path, truth, readings):
    q0, q1, spat = readings
    path = tmp_path / "v.jsonl"
    with SessionWriter.create(path, hole_distance_mm=D, bounds_mm=(39.8, 40.2)) as w:
        for j in range(len(q0)):
            for hole, q in ((0, q0), (1, q1)):
                w.insertion(location=j, hole=hole, joint_deg=q[j], joint_std_deg=[0] * 5, samples=9)
        for place, q in spat.items():
            for k, row in enumerate(q):
                w.spat(place=place, articulation=k, joint_deg=row, joint_std_deg=[0] * 5, samples=9)
    session = read_session(path)
    worse = longer_stylus(scaled(truth, 1.002), 0.3)
    v = verify_session(
        session,
        {"nominal": worse, "calibrated": truth},
        mpe_length_mm=0.05,
        mpe_spat_mm=0.05,
        rule=SIMPLE,
    )
    assert v.length["nominal"].max_abs_mm == pytest.approx(0.002 * D, rel=1e-6)
    assert v.length["calibrated"].max_abs_mm < 1e-8
    assert v.spat["calibrated"].max_mm < 1e-8
    assert v.length["nominal"].passed is False  # 0.0801 mm > 0.05 mm
    assert v.spat["nominal"].passed is False
    assert v.passed is True  # the verified (last) model passes both
    gains = v.improvement()
    assert gains["length_max_abs"] > 1e5 and gains["spat_max"] > 1e5
    doc = json.loads(json.dumps(v.to_json()))
    assert doc["verified_model"] == "calibrated" and doc["passed"] is True
    assert doc["session"]["digest"] == session.digest
    assert len(doc["spat"]["nominal"]["places"]) == 2
    text = format_report(v)
    assert "Length test (E_Uni-like)" in text and "6 locations" in text
    assert "SPAT, L_Dia-like" in text and "2 places, 8 articulations" in text
    assert "Verdict for calibrated: PASS" in text


def test_verify_session_refuses_what_it_cannot_evaluate(tmp_path):
    path = tmp_path / "empty.jsonl"
    SessionWriter.create(path, hole_distance_mm=D, bounds_mm=(39.8, 40.2)).close()
    session = read_session(path)
    model = load_preset("paper-nominal")
    with pytest.raises(ValueError, match="no complete length-test location"):
        verify_session(session, {"m": model}, tests=("length",))
    with pytest.raises(ValueError, match="no articulation-test place"):
        verify_session(session, {"m": model}, tests=("spat",))
    with pytest.raises(ValueError, match="unknown tests"):
        verify_session(session, {"m": model}, tests=("roundness",))
