"""A mistake the prompt checks miss, named by the solve and re-taken while the arm is connected.

``calibrate --emulate --seed 2 --repeats 4 --emulate-mistakes 3`` (the default
design) plants a 0.33 mm mis-seat at location 2, hole 1: too small for the
prompt's checks and their review, large enough for the robust solve to leave
the pair out. The flow must then say so, re-take the pair with the same
prompts (the old readings refused and undone in the session file), solve
again without it, and install the calibration.
"""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest

from idcmm.calibration.session import read_session
from idcmm.daemon.cli import main

SOLVE_SAID = "the solve left it out of the fit"


@pytest.mark.slow
def test_a_mis_seat_the_prompt_missed_is_named_by_the_solve_retaken_and_installed(tmp_path):
    session, out = tmp_path / "s.jsonl", tmp_path / "cal.json"
    target = tmp_path / "daemon" / "calibration.json"
    target.parent.mkdir()
    argv = ["calibrate", "--emulate", "--yes", "--json", "--seed", "2", "--repeats", "4",
            "--emulate-mistakes", "3", "--session", str(session), "--out", str(out),
            "--install", "--install-to", str(target)]  # fmt: skip
    stdout, shown = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(shown):
        code = main(argv)
    text = shown.getvalue()
    assert code == 0, text[-3000:]
    doc = json.loads(stdout.getvalue())
    mis_seat = [m for m in doc["bench"]["mistakes"] if m["kind"] == "mis-seat"]
    assert [(m["location"], m["hole"]) for m in mis_seat] == [(2, 1)]
    assert all(m["caught"] for m in doc["bench"]["mistakes"])
    assert doc["bench"]["retaken_after_solve"] == ["location 2"]
    assert "location 2 stands out" in text and "re-measure now? [Y/n] yes" in text
    assert not [o for o in doc["outliers"] if o.get("location") == 2]  # the second solve
    assert f"installed {target}" in text and target.is_file()

    s = read_session(session)
    at = {h: [r for r in s.refusals if (r.refused, r.location, r.hole) == ("insertion", 2, h)]
          for h in (0, 1)}  # fmt: skip
    # the prompt let it through: the only refusals of the pair are the solve's
    assert [len(at[h]) for h in (0, 1)] == [1, 1]
    assert all(SOLVE_SAID in r[0].reason for r in at.values())
    # the re-take is in the session, and is the operator's ordinary seating this time
    bad = np.array(at[1][0].joint_deg)
    assert np.max(np.abs(np.array(s.insertions[(2, 1)].joint_deg) - bad)) > 0.01
