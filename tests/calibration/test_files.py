"""Calibration files: round trips, atomic writes, and every refusal with its field path."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.fileio import FileFormatError
from idcmm.calibration.files import calibration_document, read_calibration, write_calibration
from idcmm.calibration.model import PARAMETER_NAMES
from idcmm.calibration.presets import load_preset, preset_path
from idcmm.calibration.solver.noise import NoiseModel
from idcmm.calibration.uncertainty import CalibrationCovariance


def good_doc() -> dict:
    return json.loads(preset_path("paper-true").read_text())


def write(tmp_path: Path, doc, name: str = "cal.json") -> Path:
    path = tmp_path / name
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return path


def test_round_trip_keeps_numbers_beta_arm_and_provenance(tmp_path):
    model = load_preset("paper-true")
    joints = (model.joints[0], model.joints[1], *model.joints[2:])
    from dataclasses import replace

    joints = (joints[0], joints[1], replace(joints[2], beta_deg=0.0165), *joints[3:])
    model = model.replace(
        joints=joints,
        arm={"product": "MicroScribe3D", "model": "DX", "serial": "40937"},
        provenance={"method": "test", "stats": {"mean_mm": 0.03}},
    )
    path = tmp_path / "out.json"
    write_calibration(model, path)
    back = read_calibration(path)
    assert back == model
    assert back.joints[2].beta_deg == 0.0165
    assert json.loads(path.read_text())["format"] == "idcmm-calibration/1"


def test_save_replaces_atomically_and_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "cal.json"
    write_calibration(load_preset("paper-nominal"), path)
    write_calibration(load_preset("paper-true"), path)
    assert read_calibration(path) == load_preset("paper-true")
    assert [p.name for p in tmp_path.iterdir()] == ["cal.json"]


@pytest.mark.parametrize(
    ("mutate", "field", "reason"),
    [
        (lambda d: d.update(colour="red"), "colour", "Extra inputs"),
        (lambda d: d["joints"][2].update(scale=-1.0), "joints[2].scale", "greater than 0"),
        (lambda d: d["joints"][2].update(scale=0), "joints[2].scale", "greater than 0"),
        (lambda d: d["joints"][1].update(a_mm="260"), "joints[1].a_mm", "valid number"),
        (lambda d: d["joints"].pop(), "joints", "at least 5"),
        (lambda d: d["joints"].append(d["joints"][0]), "joints", "at most 5"),
        (lambda d: d["joints"][0].pop("d_mm"), "joints[0].d_mm", "Field required"),
        (lambda d: d["joints"][4].update(wobble=1), "joints[4].wobble", "Extra inputs"),
        (lambda d: d.update(tip_mm=[0, 0]), "tip_mm", "at least 3"),
        (lambda d: d.update(format="idcmm-calibration/2"), "format", "idcmm-calibration/1"),
        (lambda d: d["fixture"].update(hole_distance_mm=0), "fixture.hole_distance_mm", "> 0"),
        (lambda d: d.pop("fixture"), "fixture", "Field required"),
    ],
)
def test_bad_files_are_refused_with_file_field_and_reason(tmp_path, mutate, field, reason):
    doc = good_doc()
    mutate(doc)
    path = write(tmp_path, doc)
    with pytest.raises(FileFormatError) as err:
        read_calibration(path)
    message = str(err.value)
    assert str(path) in message
    assert f"{field}:" in message
    assert reason.replace("> 0", "greater than 0") in message


def test_non_finite_numbers_are_refused(tmp_path):
    text = preset_path("paper-true").read_text().replace('"d_mm": 211.24', '"d_mm": NaN')
    path = write(tmp_path, text)
    with pytest.raises(FileFormatError, match=r"joints\[0\]\.d_mm"):
        read_calibration(path)
    text = preset_path("paper-true").read_text().replace('"scale": 0.999', '"scale": Infinity')
    with pytest.raises(FileFormatError, match=r"joints\[0\]\.scale"):
        read_calibration(write(tmp_path, text, "inf.json"))


def test_not_json_and_missing_file_are_clear_errors(tmp_path):
    with pytest.raises(FileFormatError, match="Invalid JSON"):
        read_calibration(write(tmp_path, "{ nope"))
    with pytest.raises(FileFormatError, match="cannot read"):
        read_calibration(tmp_path / "absent.json")


def test_wrong_joint_count_message_names_the_joints_field(tmp_path):
    doc = good_doc()
    doc["joints"] = doc["joints"][:4]
    with pytest.raises(FileFormatError) as err:
        read_calibration(write(tmp_path, doc))
    assert err.value.problems[0][0] == "joints"


def covariance_of(model) -> CalibrationCovariance:
    free = ("a2", "alpha3", "e2", "hx")
    cov = np.diag([1e-4, 4e-6, 1e-6, 2.5e-5])
    cov[0, 3] = cov[3, 0] = 3e-5
    noise = NoiseModel.from_counts((16384, 16384, 8192, 4096, 4096), repeatability_deg=[0.003] * 5)
    held = {n: "held for the test" for n in PARAMETER_NAMES if n not in free}
    return CalibrationCovariance(free, cov, held, noise)


def test_the_covariance_round_trips_and_an_older_file_has_none(tmp_path):
    model = load_preset("paper-true")
    assert model.covariance is None  # the preset predates the field: still valid
    model = model.replace(covariance=covariance_of(model))
    path = tmp_path / "cov.json"
    write_calibration(model, path)
    doc = json.loads(path.read_text())
    assert doc["covariance"]["parameters"] == ["a2", "alpha3", "e2", "hx"]
    assert doc["covariance"]["noise"]["seating_hole_mm"] == model.covariance.noise.seating_hole_mm
    back = read_calibration(path).covariance
    np.testing.assert_array_equal(back.covariance, model.covariance.covariance)
    assert back.held == model.covariance.held
    assert back.noise == model.covariance.noise
    # new numbers make the old covariance meaningless: a replaced tip drops it
    assert model.replace(tip_mm=(1.0, 2.0, 3.0)).covariance is None
    assert model.replace(provenance={"x": 1}).covariance is model.covariance


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda c: c["matrix"][0].__setitem__(1, 1.0), "symmetric"),
        (lambda c: c["parameters"].__setitem__(0, "zz"), "unknown parameter"),
        (lambda c: c["matrix"].pop(), "matrix"),
        (lambda c: c["noise"].pop("counts_per_rev"), "noise model"),
        (lambda c: c.pop("held"), "held"),
    ],
)
def test_a_bad_covariance_is_refused_naming_it(tmp_path, mutate, reason):
    model = load_preset("paper-true")
    doc = calibration_document(model.replace(covariance=covariance_of(model)))
    mutate(doc["covariance"])
    with pytest.raises(FileFormatError, match=f"covariance.*{reason}") as err:
        read_calibration(write(tmp_path, doc))
    assert str(tmp_path) in str(err.value)
