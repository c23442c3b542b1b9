"""``idcmmd watch``'s note on the calibration: its age, its last check, RECALIBRATE and why."""

from __future__ import annotations

from idcmm.daemon.commands.watch import Notices, calibration_note


def test_the_note_shows_age_and_last_check_and_says_recalibrate():
    cal = {
        "digest": "abc",
        "age_days": 12.4,
        "last_check": {"time": "2026-12-24T10:00:00+00:00", "verdict": "drifted", "worst": "x"},
        "recalibrate": "the check of 2026-12-24 found the arm drifted: x",
    }
    assert calibration_note(cal) == " (12 d old, checked 2026-12-24 drifted)  RECALIBRATE"
    said = Notices().lines("arm0", {"calibration": cal})
    assert said == [
        "idcmmd watch: arm0: RECALIBRATE: the check of 2026-12-24 found the arm drifted: x"
    ]
    fresh = {"digest": "abc", "age_days": 0.2, "last_check": None, "recalibrate": None}
    assert calibration_note(fresh) == " (0 d old, never checked)"
    # an older daemon's status: none of the fields, nothing to say
    assert calibration_note({"digest": "abc"}) == "" and calibration_note(None) == ""
