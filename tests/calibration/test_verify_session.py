"""The session file's ``spat`` records: round trip, replace, undo, backward compatibility."""

from __future__ import annotations

import json

import numpy as np
import pytest

from idcmm.calibration.fileio import FileFormatError
from idcmm.calibration.session import SessionWriter, read_session


def new(path):
    return SessionWriter.create(path, hole_distance_mm=40.05, bounds_mm=(39.8, 40.2))


def spat(w, place, art, base=0.0):
    return w.spat(
        place=place,
        articulation=art,
        joint_deg=[base + place, 10.0 + art, 20.0, 30.0, 40.0],
        joint_std_deg=[0.002] * 5,
        samples=30,
    )


def test_spat_records_round_trip_replace_and_undo(tmp_path):
    path = tmp_path / "s.jsonl"
    with new(path) as w:
        w.insertion(location=0, hole=0, joint_deg=[1] * 5, joint_std_deg=[0] * 5, samples=5)
        spat(w, 0, 0)
        spat(w, 0, 1)
        spat(w, 0, 2)
        spat(w, 1, 0)
        spat(w, 1, 1)
        spat(w, 0, 1, base=100.0)  # re-taken: replaces
        w.undo_spat(place=1, articulation=0)
    s = read_session(path)
    got = s.spat_readings()
    assert sorted(got) == [0, 1]
    arts0, q0 = got[0]
    assert arts0 == [0, 1, 2]
    np.testing.assert_array_equal(q0[:, 0], [0.0, 100.0, 0.0])
    np.testing.assert_array_equal(q0[:, 1], [10.0, 11.0, 12.0])
    assert got[1][0] == [1]
    assert s.insertions[(0, 0)].joint_deg == [1.0] * 5
    lines = [json.loads(x) for x in path.read_text().splitlines()[1:]]
    assert lines[1]["kind"] == "spat" and lines[1]["place"] == 0 and lines[1]["articulation"] == 0
    assert lines[-1] == {**lines[-1], "kind": "undo", "undo": "spat", "articulation": 0}


def test_other_undo_records_stay_as_they_were(tmp_path):
    """An insertion's undo is written without an ``articulation`` key (older readers agree)."""
    path = tmp_path / "s.jsonl"
    with new(path) as w:
        w.insertion(location=0, hole=0, joint_deg=[1] * 5, joint_std_deg=[0] * 5, samples=5)
        w.undo(kind="insertion", location=0, hole=0)
    undo = json.loads(path.read_text().splitlines()[-1])
    assert set(undo) == {"kind", "undo", "location", "hole", "t"}
    assert read_session(path).insertions == {}


@pytest.mark.parametrize(
    ("record", "needle"),
    [
        ({"kind": "undo", "undo": "spat", "location": 0, "hole": 0}, "articulation"),
        (
            {"kind": "undo", "undo": "insertion", "location": 0, "hole": 0, "articulation": 1},
            "only",
        ),
        ({"kind": "spat", "place": 0, "articulation": -1}, "articulation"),
        ({"kind": "spat", "place": 0, "articulation": 0, "hole": 1}, "hole"),
    ],
)
def test_bad_spat_lines_are_refused_with_their_line(tmp_path, record, needle):
    path = tmp_path / "s.jsonl"
    new(path).close()
    full = {
        "joint_deg": [0.0] * 5,
        "joint_std_deg": [0.0] * 5,
        "samples": 3,
        "t": "2026-01-01T00:00:00Z",
    }
    line = {**record, "t": full["t"]} if record["kind"] == "undo" else {**full, **record}
    with path.open("a") as fh:
        fh.write(json.dumps(line) + "\n")
        fh.write(json.dumps(line) + "\n")  # not the last line: refused, not skipped as torn
    with pytest.raises(FileFormatError) as err:
        read_session(path)
    assert f"{path}:2" in str(err.value) and needle in str(err.value)


def test_resume_keeps_spat_records(tmp_path):
    path = tmp_path / "s.jsonl"
    with new(path) as w:
        spat(w, 0, 0)
    with path.open("a") as fh:
        fh.write('{"kind": "spat", "pla')  # torn by a crash
    with SessionWriter.resume(path) as w:
        assert (0, 0) in w.session.spat
        spat(w, 0, 1)
    s = read_session(path)
    assert s.warnings == [] and sorted(s.spat) == [(0, 0), (0, 1)]
