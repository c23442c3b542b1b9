"""Fuzzing the file loaders: any input is a valid object or our own clear error.

Hypothesis drives three kinds of input into the calibration and session
readers: arbitrary bytes, arbitrary JSON values, and valid documents with one
field replaced by an arbitrary JSON value. Anything but a model or a
:class:`FileFormatError` (with the file named) is a bug. Cases it once found
are kept below as explicit examples.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from idcmm.calibration.fileio import FileFormatError
from idcmm.calibration.files import parse_calibration
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.presets import preset_path
from idcmm.calibration.session import read_session

GOOD_CAL = json.loads(preset_path("paper-true").read_text())
GOOD_SESSION_LINES = [
    {
        "format": "idcmm-session/1",
        "fixture": {"hole_distance_mm": 40.05, "bounds_mm": [39.8, 40.2]},
        "arm": {"serial": "1"},
        "created": "2026-12-13T01:52:49Z",
    },
    {
        "kind": "insertion",
        "location": 0,
        "hole": 0,
        "joint_deg": [1.0, 2.0, 3.0, 4.0, 5.0],
        "joint_std_deg": [0.0, 0.0, 0.0, 0.0, 0.0],
        "samples": 40,
        "t": "2026-12-13T01:52:49Z",
    },
]

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.integers(min_value=-(10**400), max_value=10**400)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20),
    lambda children: (
        st.lists(children, max_size=6) | st.dictionaries(st.text(max_size=10), children, max_size=6)
    ),
    max_leaves=20,
)

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def paths(doc):
    """Every (container, key) pair inside a JSON document."""
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield doc, k
            yield from paths(v)
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield doc, i
            yield from paths(v)


def check_calibration(data: bytes) -> None:
    try:
        model = parse_calibration(data, "fuzz.json")
    except FileFormatError as exc:
        assert str(exc).startswith("fuzz.json")
        return
    assert isinstance(model, KinematicModel)


@FUZZ
@given(st.binary(max_size=400))
@example(b"")
@example(b"\xff\xfe")
@example(b'{"format": "idcmm-calibration/1", "tip_mm": [1e999, 0, 0]}')
def test_calibration_loader_on_arbitrary_bytes(data):
    check_calibration(data)


@FUZZ
@given(json_values)
def test_calibration_loader_on_arbitrary_json(value):
    check_calibration(json.dumps(value).encode())


@FUZZ
@given(st.data(), json_values)
@example(None, 10**400)  # an integer too large for a float
def test_calibration_loader_on_valid_documents_with_one_field_replaced(data, value):
    doc = json.loads(json.dumps(GOOD_CAL))
    if data is not None:
        spots = list(paths(doc))
        container, key = data.draw(st.sampled_from(spots))
    else:
        container, key = doc["joints"][0], "a_mm"
    container[key] = value
    check_calibration(json.dumps(doc).encode())


_tmp = Path(tempfile.mkdtemp(prefix="idcmm-fuzz-"))


def check_session(data: bytes) -> None:
    path = _tmp / "s.jsonl"
    path.write_bytes(data)
    try:
        session = read_session(path)
    except FileFormatError as exc:
        assert str(exc).startswith(str(path))
        return
    assert session.header.format == "idcmm-session/1"
    for (loc, hole), rec in session.insertions.items():
        assert rec.location == loc and rec.hole == hole


@FUZZ
@given(st.binary(max_size=400))
@example(b"\n\n\n")
@example(b"\xc3\x28\n")
def test_session_loader_on_arbitrary_bytes(data):
    check_session(data)


@FUZZ
@given(st.data(), json_values)
def test_session_loader_on_valid_lines_with_one_field_replaced(data, value):
    lines = json.loads(json.dumps(GOOD_SESSION_LINES))
    spots = list(paths(lines))
    container, key = data.draw(st.sampled_from(spots))
    container[key] = value
    cut = data.draw(st.integers(min_value=0, max_value=3))
    text = "\n".join(json.dumps(x) for x in lines) + "\n"
    check_session(text.encode()[: len(text) - cut])


@FUZZ
@given(st.lists(st.binary(max_size=60), max_size=5))
def test_session_loader_on_valid_header_then_garbage_lines(lines):
    head = json.dumps(GOOD_SESSION_LINES[0]).encode() + b"\n"
    check_session(head + b"\n".join(lines))


def teardown_module() -> None:
    for p in _tmp.iterdir():
        os.unlink(p)
    _tmp.rmdir()
