"""A person's mistakes at the prompt (``--emulate-mistakes``), caught in all three bench flows.

Each flow runs twice on the emulated arm over a real pseudo-terminal, with the
same seed: once with an operator who does what the prompts say, once with one
who makes a wrong hole, a mis-seat of 0.3–0.5 mm, a lifted ball (and, in
``verify``, a pedal pressed twice). Every
planted mistake must be refused (a ``refusal`` record at its step, with a
reason in the technician's words) and the session must end holding the same
readings as the clean one: a mistake that got through would leave its reading
(≥ 2 encoder counts away) in the session.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.files import write_calibration
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import Session, read_session
from idcmm.daemon.cli import main

#: One count of the emulated arm's encoders (deg); a still window may land one count off.
COUNT_DEG = 360.0 / 16384

#: What a technician is told for each kind of mistake (the refusal's reason).
SAID = {
    "wrong hole": ("hole", "Insert again"),
    "mis-seat": ("fully seated", "again"),
    "lifted ball": ("seat", "again"),
    "double press": ("pressed twice", "again"),
}


def run(argv: list[str]) -> tuple[int, str, str]:
    """Exit status, standard output and the display (standard error, or output without --json)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    shown = err.getvalue() if "--json" in argv else out.getvalue() + err.getvalue()
    return code, out.getvalue(), shown


def readings(s: Session) -> dict[tuple, np.ndarray]:
    """Every accepted reading of the session by what it is."""
    out: dict[tuple, np.ndarray] = {}
    for (loc, hole), r in s.insertions.items():
        out[("insertion", loc, hole)] = np.array(r.joint_deg)
    for r in s.repeats:
        out[("repeat", r.location, r.hole)] = np.array(r.joint_deg)
    for (place, art), r in s.spat.items():
        out[("spat", place, art)] = np.array(r.joint_deg)
    return out


def refused_at(s: Session, kind: str, where: tuple[int, int]) -> list[str]:
    """The reasons the session refused readings of one step."""
    reasons = []
    for r in s.refusals:
        at = (r.location, r.articulation if r.refused == "spat" else r.hole)
        if r.refused == kind and at == where:
            reasons.append(r.reason)
    return reasons


def check_caught(clean: Path, mistaken: Path, planted: list[dict]) -> None:
    a, b = read_session(clean), read_session(mistaken)
    ra, rb = readings(a), readings(b)
    assert sorted(ra) == sorted(rb)
    off = {k: float(np.max(np.abs(ra[k] - rb[k]))) for k in ra}
    assert max(off.values()) <= 1.01 * COUNT_DEG, {k: v for k, v in off.items() if v > COUNT_DEG}
    assert planted, "no mistake was planted"
    for m in planted:
        where = (m["place"], m["articulation"]) if m["record"] == "spat" else (
            m["location"], m["hole"])  # fmt: skip
        reasons = refused_at(b, m["record"], where)
        assert reasons, f"{m} was not refused"
        first, then = SAID[m["kind"]]
        assert any(first in r and then in r for r in reasons), (m, reasons)
    assert not a.refusals, [r.reason for r in a.refusals]  # a careful operator is never refused


@pytest.mark.slow
def test_calibrate_catches_every_mistake_and_ends_with_the_clean_readings(tmp_path):
    design = ["--locations", "8", "--validation", "2", "--repeats", "4", "--cone-places", "2",
              "--cone-held-out", "0", "--articulations", "6", "--seed", "2"]  # fmt: skip
    paths = {}
    for n in (0, 3):
        paths[n] = tmp_path / f"m{n}.jsonl"
        argv = ["calibrate", "--emulate", "--yes", *design, "--no-solve",
                "--session", str(paths[n]), "--emulate-mistakes", str(n)]  # fmt: skip
        code, _, err = run(argv)
        assert code == 0, err[-3000:]
    lines = [x for x in err.splitlines() if x.startswith("emulated operator will make")]
    assert len(lines) == 3
    assert "refused: " in err and "bench time taken: " in err
    check_caught(paths[0], paths[3], _planted(lines))


def _planted(lines: list[str]) -> list[dict]:
    """The planted mistakes as the display named them ("… at validation location 4, hole 1")."""
    out = []
    for line in lines:
        what, _, where = line.partition(": ")[2].partition(" at ")
        kind = next(k for k in SAID if what.startswith(k))
        a, b = (int(x) for x in re.findall(r"\d+", where))
        if "articulation" in where:
            out.append({"kind": kind, "record": "spat", "place": a, "articulation": b})
        elif where.startswith("repeat"):  # the display counts repeats from 1
            out.append({"kind": kind, "record": "repeat", "location": a - 1, "hole": b})
        else:
            out.append({"kind": kind, "record": "insertion", "location": a, "hole": b})
    return out


@pytest.mark.slow
def test_verify_catches_every_mistake_and_reports_the_clean_figures(tmp_path):
    design = ["--calibration", "preset:paper-true", "--locations", "6", "--places", "2",
              "--articulations", "5", "--seed", "4"]  # fmt: skip
    docs, paths = {}, {}
    for n in (0, 3):
        paths[n] = tmp_path / f"v{n}.jsonl"
        argv = ["verify", "--emulate", "--yes", "--json", *design, "--session", str(paths[n]),
                "--emulate-mistakes", str(n and 4)]  # fmt: skip
        code, out, err = run(argv)
        assert code == 0, err[-3000:]
        docs[n] = json.loads(out)
    bench = docs[3]["bench"]
    kinds = sorted(m["kind"] for m in bench["mistakes"])
    assert kinds == ["double press", "lifted ball", "mis-seat", "wrong hole"]
    assert all(m["caught"] for m in bench["mistakes"])
    assert bench["refusals"]["total"] >= 4 and docs[0]["bench"]["refusals"]["total"] == 0
    assert bench["actual"]["seconds"] > docs[0]["bench"]["actual"]["seconds"]
    check_caught(paths[0], paths[3], bench["mistakes"])


@pytest.mark.slow
def test_probe_pivot_catches_lifted_balls_and_finds_the_same_tip(tmp_path):
    true = load_preset("paper-true")
    cal = tmp_path / "old.json"
    write_calibration(true.replace(tip_mm=(*true.tip_mm[:2], true.tip_mm[2] + 3.0)), cal)
    paths, tips = {}, {}
    for n in (0, 2):
        paths[n] = tmp_path / f"p{n}.jsonl"
        out = tmp_path / f"p{n}.json"
        argv = ["probe", "pivot", "--emulate", "--yes", "--calibration", str(cal),
                "--out", str(out), "--session", str(paths[n]), "--emulate-mistakes", str(n),
                "--seed", "1"]  # fmt: skip
        code, _, err = run(argv)
        assert code == 0, err[-3000:]
        tips[n] = np.array(json.loads(out.read_text())["tip_mm"])
    lines = [x for x in err.splitlines() if x.startswith("emulated operator will make")]
    assert len(lines) == 2 and all("lifted ball" in x for x in lines)
    check_caught(paths[0], paths[2], _planted(lines))
    assert np.max(np.abs(tips[0] - tips[2])) < 0.005
