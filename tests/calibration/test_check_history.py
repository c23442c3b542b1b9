"""What the checks' history says of the calibration in force: its age, last check, recalibrate."""

from __future__ import annotations

import json
from datetime import UTC, datetime, timedelta

from idcmm.calibration.check_history import calibration_health, find_check, history_problem

NOW = datetime(2026, 12, 25, 3, 0, tzinfo=UTC)


def check(days_ago, verdict, digest="cal-a", worst=None):
    return {
        "format": "idcmm-check/1",
        "time": (NOW - timedelta(days=days_ago)).isoformat(),
        "verdict": verdict,
        "calibration": {"digest": digest, "source": "/var/lib/idcmmd/calibration.json"},
        "worst": worst or {"what": "pair 1's length error", "value_mm": 0.01, "U_mm": 0.05},
    }


def health(checks, *, made_days_ago=1.0, period=30.0):
    return calibration_health(
        checks,
        digest="cal-a",
        calibrated=NOW - timedelta(days=made_days_ago),
        now=NOW,
        period_days=period,
    )


def test_a_fresh_calibration_needs_nothing_and_says_its_age():
    h = health([])
    assert h.age_days == 1.0 and h.last_check_time is None and h.recalibrate is None


def test_a_drifted_last_check_says_recalibrate_with_its_figure():
    joint = {"what": "joint 2's zero", "value_deg": 0.0183, "U_deg": 0.0074}
    h = health([check(3, "consistent"), check(0.5, "drifted", worst=joint)])
    assert h.last_check_verdict == "drifted"
    assert h.last_check_worst == "joint 2's zero +0.0183° (U 0.0074°)"
    assert h.recalibrate is not None and "drifted: joint 2's zero +0.0183°" in h.recalibrate


def test_a_passed_check_after_a_drifted_one_clears_it():
    h = health([check(2, "drifted"), check(1, "consistent")])
    assert h.recalibrate is None and h.last_check_verdict == "consistent"
    assert h.last_check_worst == "pair 1's length error +0.0100 mm (U 0.0500 mm)"


def test_no_check_passed_within_the_period_says_recalibrate():
    old = health([check(40, "consistent")], made_days_ago=100)
    assert old.recalibrate == "no check passed within 30 days (run idcmmd check)"
    assert old.age_days == 100.0
    assert health([check(20, "consistent")], made_days_ago=100).recalibrate is None
    assert health([], made_days_ago=31).recalibrate is not None
    assert health([], made_days_ago=31, period=60).recalibrate is None


def test_only_the_calibration_in_force_counts():
    others = [check(0.1, "drifted", digest="cal-b")]
    assert health(others).recalibrate is None and health(others).last_check_time is None
    assert health(others, made_days_ago=45).recalibrate is not None


def test_only_a_history_takes_a_check_line(tmp_path):
    path = tmp_path / "h.jsonl"
    assert history_problem(path) is None  # a new one
    lines = [json.dumps(check(2, "consistent")), json.dumps(check(1, "drifted"))]
    path.write_text("\n".join(lines) + "\n" + '{"format": "idcm')  # torn by a crash
    assert history_problem(path) is None
    path.write_text('{"format": "idcmm-session/1", "meta": {}}\n{"kind": "insertion"}\n')
    assert history_problem(path) == (
        "line 1 is an idcmm-session/1 document, expected a check history (idcmm-check/1 JSON lines)"
    )
    path.write_text(json.dumps({"format": "idcmm-frame/1", "origin_mm": [0, 0, 0]}, indent=2))
    assert history_problem(path).startswith("this is an idcmm-frame/1 file, expected a check")
    path.write_text(lines[0] + "\nnot json\n" + lines[1] + "\n")
    assert history_problem(path).startswith("line 2 is not JSON")


def test_a_check_evaluated_again_is_found_by_its_session_and_calibration():
    first = {**check(1, "consistent"), "session": "/s.jsonl", "session_created": "T1"}
    again = {**check(0, "consistent"), "session": "/s.jsonl", "session_created": "T1"}
    assert find_check([first], again) is first
    for other in ({"session_created": "T2"}, {"session": "/t.jsonl"}, {"calibration": {}}):
        assert find_check([first], {**again, **other}) is None
