"""Session files: durable appends, torn tails, bad lines by number, undo and resume."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.fileio import FileFormatError
from idcmm.calibration.session import SessionWriter, read_session


def new_session(path: Path, **kw) -> SessionWriter:
    return SessionWriter.create(
        path, hole_distance_mm=40.05, bounds_mm=(39.8, 40.2), arm={"serial": "40937"}, **kw
    )


def add(w: SessionWriter, loc: int, hole: int, base: float = 0.0, **kw):
    return w.insertion(
        location=loc,
        hole=hole,
        joint_deg=[base + loc, 10.0 + hole, 20.0, 30.0, 40.0],
        joint_std_deg=[0.001] * 5,
        samples=40,
        **kw,
    )


def test_round_trip_pairs_and_header(tmp_path):
    path = tmp_path / "s.jsonl"
    with new_session(path, meta={"seed": 3}) as w:
        for loc in range(3):
            add(w, loc, 0)
            add(w, loc, 1)
        add(w, 3, 0)
        add(w, 4, 0, validation=True)
        add(w, 4, 1, validation=True)
    s = read_session(path)
    assert s.header.fixture.hole_distance_mm == 40.05
    assert s.header.fixture.bounds_mm == (39.8, 40.2)
    assert s.header.arm == {"serial": "40937"} and s.header.meta == {"seed": 3}
    assert s.complete_locations() == [0, 1, 2, 4]
    assert s.complete_locations(validation=False) == [0, 1, 2]
    assert s.complete_locations(validation=True) == [4]
    assert s.incomplete_locations() == [3]
    q0, q1, locs = s.pairs(validation=False)
    assert q0.shape == q1.shape == (3, 5)
    np.testing.assert_array_equal(locs, [0, 1, 2])
    np.testing.assert_array_equal(q0[:, 0], [0, 1, 2])
    np.testing.assert_array_equal(q1[:, 1], [11, 11, 11])
    assert s.warnings == []
    lines = path.read_text().splitlines()
    assert len(lines) == 1 + 9
    assert json.loads(lines[1])["kind"] == "insertion"


def test_every_record_is_on_disk_when_append_returns(tmp_path):
    path = tmp_path / "s.jsonl"
    w = new_session(path)
    add(w, 0, 0)
    # Another reader sees it before the writer is closed.
    assert read_session(path).insertions[(0, 0)].joint_deg[0] == 0.0
    w.close()


def test_torn_last_line_is_reported_and_skipped(tmp_path):
    path = tmp_path / "s.jsonl"
    with new_session(path) as w:
        add(w, 0, 0)
        add(w, 0, 1)
    with path.open("a") as fh:
        fh.write('{"kind": "insertion", "location": 1, "ho')
    s = read_session(path)
    assert s.complete_locations() == [0]
    assert len(s.warnings) == 1 and ":4:" in s.warnings[0] and "incomplete" in s.warnings[0]


def test_bad_middle_lines_are_refused_with_their_numbers(tmp_path):
    path = tmp_path / "s.jsonl"
    with new_session(path) as w:
        add(w, 0, 0)
        add(w, 0, 1)
        add(w, 1, 0)
    lines = path.read_text().splitlines()
    rec = json.loads(lines[2])
    rec["hole"] = 2
    lines[2] = json.dumps(rec)
    lines[3] = "garbage"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(FileFormatError) as err:
        read_session(path)
    text = str(err.value)
    assert f"{path}:3" in text and "hole" in text and "bad record lines: 3, 4" in text


@pytest.mark.parametrize(
    ("mutate", "needle"),
    [
        (lambda h: h.update(format="idcmm-session/9"), "format"),
        (lambda h: h["fixture"].update(hole_distance_mm=41.0), "outside bounds"),
        (lambda h: h.pop("created"), "created"),
        (lambda h: h.update(extra=1), "extra"),
    ],
)
def test_bad_header_is_refused_on_line_1(tmp_path, mutate, needle):
    path = tmp_path / "s.jsonl"
    new_session(path).close()
    header = json.loads(path.read_text())
    mutate(header)
    path.write_text(json.dumps(header) + "\n")
    with pytest.raises(FileFormatError) as err:
        read_session(path)
    assert f"{path}:1" in str(err.value) and needle in str(err.value)


def test_empty_and_headerless_files_are_refused(tmp_path):
    empty = tmp_path / "empty.jsonl"
    empty.write_bytes(b"")
    with pytest.raises(FileFormatError, match="empty file"):
        read_session(empty)
    torn = tmp_path / "torn.jsonl"
    torn.write_bytes(b'{"format": "idcmm-se')
    with pytest.raises(FileFormatError, match="header line is torn"):
        read_session(torn)


def test_later_insertion_replaces_and_undo_removes(tmp_path):
    path = tmp_path / "s.jsonl"
    with new_session(path) as w:
        add(w, 0, 0)
        add(w, 0, 1)
        add(w, 0, 1, base=100.0)  # re-measured
        add(w, 1, 0)
        w.undo(kind="insertion", location=1, hole=0)
        w.insertion(
            location=0, hole=0, joint_deg=[1] * 5, joint_std_deg=[0] * 5, samples=5, kind="repeat"
        )
        w.insertion(
            location=1, hole=0, joint_deg=[2] * 5, joint_std_deg=[0] * 5, samples=5, kind="repeat"
        )
        w.undo(kind="repeat", location=1, hole=0)
    s = read_session(path)
    assert s.insertions[(0, 1)].joint_deg[0] == 100.0
    assert (1, 0) not in s.insertions
    assert [r.location for r in s.repeats] == [0]
    assert len(s.log) == 8


def test_resume_cuts_a_torn_tail_and_continues(tmp_path):
    path = tmp_path / "s.jsonl"
    with new_session(path) as w:
        add(w, 0, 0)
    with path.open("a") as fh:
        fh.write('{"kind": "insert')
    with SessionWriter.resume(path) as w:
        assert (0, 0) in w.session.insertions
        add(w, 0, 1)
    s = read_session(path)
    assert s.warnings == [] and s.complete_locations() == [0]


def test_create_refuses_to_overwrite(tmp_path):
    path = tmp_path / "s.jsonl"
    new_session(path).close()
    with pytest.raises(FileExistsError):
        new_session(path)


def test_bad_record_values_are_refused_before_writing(tmp_path):
    path = tmp_path / "s.jsonl"
    with new_session(path) as w:
        with pytest.raises(ValueError):
            w.insertion(location=0, hole=0, joint_deg=[1] * 4, joint_std_deg=[0] * 5, samples=1)
        with pytest.raises(ValueError):
            w.insertion(
                location=0, hole=0, joint_deg=[float("nan")] * 5, joint_std_deg=[0] * 5, samples=1
            )
    assert len(path.read_text().splitlines()) == 1


def test_digest_identifies_the_content(tmp_path):
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    with new_session(a) as w:
        add(w, 0, 0)
    b.write_bytes(a.read_bytes())
    assert read_session(a).digest == read_session(b).digest
    with SessionWriter.resume(b) as w:
        add(w, 0, 1)
    assert read_session(a).digest != read_session(b).digest


def test_counts_per_revolution_are_optional_and_checked(tmp_path):
    with new_session(tmp_path / "a.jsonl", counts_per_rev=(16384, 16384, 8192, 4096, 4096)):
        pass
    assert read_session(tmp_path / "a.jsonl").header.counts_per_rev == [
        16384, 16384, 8192, 4096, 4096
    ]  # fmt: skip
    with new_session(tmp_path / "b.jsonl"):
        pass
    assert "counts_per_rev" not in (tmp_path / "b.jsonl").read_text()  # an older file's header
    assert read_session(tmp_path / "b.jsonl").header.counts_per_rev is None
    header = json.loads((tmp_path / "a.jsonl").read_text())
    header["counts_per_rev"] = [16384, 0, 8192, 4096, 4096]
    (tmp_path / "c.jsonl").write_text(json.dumps(header) + "\n")
    with pytest.raises(FileFormatError, match="counts_per_rev"):
        read_session(tmp_path / "c.jsonl")


@pytest.mark.parametrize("kind", ["insertion", "spat"])
def test_a_joint_reading_beyond_a_turn_either_side_is_refused_naming_the_line(tmp_path, kind):
    """1e308 is finite but no angle: refused on load with the file and line, not a numpy
    overflow in the solve."""
    path = tmp_path / "s.jsonl"
    with new_session(path) as w:
        add(w, 0, 0)
        add(w, 0, 1)
        if kind == "spat":
            w.spat(place=0, articulation=0, joint_deg=[1, 2, 3, 4, 5],
                   joint_std_deg=[0.001] * 5, samples=40)  # fmt: skip
    lines = path.read_text().splitlines()
    n = 3 if kind == "insertion" else 4
    doc = json.loads(lines[n - 1])
    doc["joint_deg"][1] = 1e308
    lines[n - 1] = json.dumps(doc)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(FileFormatError) as err:
        read_session(path)
    text = str(err.value)
    assert f"s.jsonl:{n}" in text and "joint_deg[1]" in text and "720" in text, text
    doc["joint_deg"][1] = 719.0  # within the bound: read
    lines[n - 1] = json.dumps(doc)
    path.write_text("\n".join(lines) + "\n")
    read_session(path)
