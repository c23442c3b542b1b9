"""``idcmmd verify`` end to end: the emulated arm over a real pty, the guide, the session file."""

from __future__ import annotations

import contextlib
import io
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.collect import Insertion
from idcmm.calibration.files import read_calibration
from idcmm.calibration.planning.verification import VerificationPlan
from idcmm.calibration.session import SessionWriter, read_session
from idcmm.calibration.verify import length_test, spat_test
from idcmm.daemon.bench.display import Display
from idcmm.daemon.bench.engine import Guide
from idcmm.daemon.bench.operators import HumanOperator
from idcmm.daemon.bench.steps import SpatStep
from idcmm.daemon.bench.verification_flow import make_steps
from idcmm.daemon.cli import build_parser, main
from idcmm.daemon.commands.verify import verification_flow


def run(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["verify", *argv])
    return rc, out.getvalue(), err.getvalue()


#: One count of the emulated arm's encoders (deg).
COUNT_DEG = 360.0 / 16384


def records(path: Path) -> tuple[list[dict], np.ndarray]:
    """The session's records without timestamps, sample counts and readings; the readings.

    The emulated readings are reproducible (seeded seating, one encoder count
    per still pose) but for a count where a loaded machine delays a still
    window into the last instant of a move; how many packets fall in a still
    window depends on timing too.
    """
    lines = [json.loads(x) for x in path.read_text().splitlines()[1:]]
    drop = ("t", "samples", "joint_deg", "joint_std_deg")
    return [{k: v for k, v in r.items() if k not in drop} for r in lines], np.array(
        [r["joint_deg"] for r in lines]
    )


@pytest.fixture(scope="module")
def emulated(tmp_path_factory):
    """One emulated run of both tests with the default (simulated) calibration.

    Nine length locations: one in each (height, reach band) cell of the plan.
    """
    folder = tmp_path_factory.mktemp("verify")
    session = folder / "verify.jsonl"
    plot = folder / "errors.png"
    rc, out, err = run(
        "--emulate",
        "--yes",
        "--seed",
        "1",
        "--locations",
        "9",
        "--places",
        "2",
        "--articulations",
        "4",
        "--session",
        str(session),
        "--json",
        "--plot",
        str(plot),
    )
    assert rc == 0, err
    return {"rc": rc, "doc": json.loads(out), "err": err, "session": session, "plot": plot}


def test_both_tests_run_and_the_calibration_beats_the_nominal(emulated):
    assert emulated["rc"] == 0, emulated["err"]
    doc = emulated["doc"]
    assert doc["verified_model"] == "calibrated"
    length, spat = doc["length"], doc["spat"]
    assert length["nominal"]["n"] == length["calibrated"]["n"] == 9
    assert spat["nominal"]["n"] == spat["calibrated"]["n"] == 8
    # What the calibration bought, on the paper preset. The length test's floor on the
    # emulated arm is 0.1-0.2 mm (one encoder count of 0.022° per still pose, undithered),
    # so its gain is the smaller; the nominal misses a seat by millimetres, the calibration not.
    gains = doc["improvement"]
    assert gains["length_max_abs"] >= 2.0, gains
    assert gains["length_rms"] >= 2.0, gains
    assert gains["spat_max"] >= 5.0, gains
    assert gains["spat_two_sigma"] >= 5.0, gains
    assert length["calibrated"]["max_abs_mm"] < 0.25 < length["nominal"]["max_abs_mm"]
    assert spat["calibrated"]["max_mm"] < 0.5 < 2.0 < spat["nominal"]["max_mm"]
    assert doc["passed"] is None  # no MPE given


def test_prompts_go_to_stderr_and_readings_to_the_session(emulated):
    err = emulated["err"]
    assert "Length test, location 1 of 9 — place the cuboid" in err
    assert "Articulation test, place 2 of 2 — put the conical seat" in err
    assert "wrist turned over" in err and "collected 26 readings" in err
    session = read_session(emulated["session"])
    assert session.complete_locations() == list(range(9))
    assert sorted(session.spat) == [(p, a) for p in (0, 1) for a in range(4)]
    meta = session.header.meta
    assert meta["tool"] == "idcmmd verify" and meta["tests"] == ["length", "spat"]
    assert VerificationPlan.from_json(meta["plan"]).seed == 1
    assert session.header.arm["serial"] == "EMU-PAPER"
    assert emulated["plot"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_report_is_the_models_on_the_recorded_readings(emulated):
    """The JSON figures are the written calibration's on the session's readings."""
    doc = emulated["doc"]
    cal = read_calibration(
        emulated["session"].parent / "simulated-calibration" / "calibration.json"
    )
    assert doc["models"]["calibrated"]["digest"] == cal.digest()
    session = read_session(emulated["session"])
    q0, q1, _ = session.pairs()
    expect = length_test(cal, q0, q1, 40.05)
    got = [row["error_mm"] for row in doc["length"]["calibrated"]["locations"]]
    np.testing.assert_allclose(got, expect.errors_mm, atol=1e-12)
    spat = spat_test(cal, {p: q for p, (_, q) in session.spat_readings().items()})
    assert doc["spat"]["calibrated"]["max_mm"] == pytest.approx(spat.max_mm, abs=1e-12)


def test_mpe_verdicts_and_exit_status_offline(emulated, tmp_path):
    session = emulated["session"]
    cal = session.parent / "simulated-calibration" / "calibration.json"
    simple = ("--decision-rule", "simple")
    rc, out, _ = run(
        "--resume", str(session), "--calibration", str(cal), "--mpe-length", "1e-4", *simple
    )
    assert rc == 1  # a failed MPE is "failed" (issue 14: exit codes 0/1/2)
    assert "Verdict for calibrated: FAIL" in out and "MPE 0.0001" in out
    rc, out, _ = run(
        "--resume", str(session), "--calibration", str(cal), "--mpe-length", "5", "--mpe-spat", "5"
    )
    assert rc == 0, out
    assert "Verdict for calibrated: PASS" in out
    assert "Length test (E_Uni-like): certified length 40.0500 mm, 9 locations" in out
    assert "max |E|" in out and "max δ" in out and "2σ" in out
    rc, out, _ = run("--resume", str(session), "--calibration", "preset:paper-true", "--json")
    doc = json.loads(out)
    # the true arm's model is the floor: seating noise and one-count quantisation only
    assert doc["spat"]["calibrated"]["max_mm"] < 0.3
    assert doc["length"]["calibrated"]["max_abs_mm"] < 0.2


def test_decision_rules_offline(emulated):
    """Every figure with its U; guarded (the default) needs |E| + U ≤ MPE, simple |E| ≤ MPE."""
    session = emulated["session"]
    cal = str(session.parent / "simulated-calibration" / "calibration.json")
    rc, out, _ = run("--resume", str(session), "--calibration", cal, "--json")
    doc = json.loads(out)
    length = doc["length"]["calibrated"]
    assert doc["decision_rule"]["name"] == "guarded" and length["decision_rule"] == "guarded"
    assert all(row["U_mm"] > 0 for row in length["locations"])
    assert doc["length"]["nominal"]["max_abs_U_mm"] is None  # the EEPROM states no U
    e, u = length["max_abs_mm"], length["max_abs_U_mm"]
    worst = max(abs(r["error_mm"]) + r["U_mm"] for r in length["locations"])
    between = f"{(e + worst) / 2:.6f}"  # above every |E|, below the worst |E| + U
    argv = ("--resume", str(session), "--calibration", cal, "--mpe-length", between)
    rc, out, _ = run(*argv)
    assert rc == 1 and "Decision rule: guarded" in out and f"{e:.4f} ±{u:.4f}" in out
    # no |E| − U is out either: the readings prove neither, and the report says so
    assert "Verdict for calibrated: INDETERMINATE" in out
    rc, out, _ = run(*argv, "--decision-rule", "simple", "--json")
    doc = json.loads(out)
    assert rc == 0 and doc["passed"] is True and doc["decision_rule"]["name"] == "simple"
    assert doc["length"]["calibrated"]["margin_mm"] == pytest.approx(float(between) - e)
    assert doc["length"]["calibrated"]["decision"] == "pass"
    # guarded FAIL: some |E| − U beyond the MPE (an MPE below the largest |E| − U, if any)
    out_by = max(abs(r["error_mm"]) - r["U_mm"] for r in length["locations"])
    if out_by > 0:
        rc, out, _ = run(
            "--resume", str(session), "--calibration", cal, "--mpe-length", f"{out_by / 2:.6f}"
        )
        assert rc == 1 and "Verdict for calibrated: FAIL" in out
    # a calibration without a covariance cannot pass the guarded rule: refused up front
    rc, _, err = run(
        "--resume", str(session), "--calibration", "preset:paper-true", "--mpe-spat", "1"
    )
    assert rc == 2 and "no covariance" in err and "--decision-rule simple" in err


def test_resume_continues_exactly_where_it_stopped(emulated, tmp_path):
    full = emulated["session"]
    lines = full.read_text().splitlines(keepends=True)
    cut = tmp_path / "cut.jsonl"
    # header, 3 length insertions, then a torn line: killed mid-write at the 4th
    cut.write_text("".join(lines[:4]) + lines[4][:25])
    rc, out, err = run("--emulate", "--yes", "--resume", str(cut), "--json")
    assert rc == 0, err
    assert "resuming" in err and "3 of 26 readings already recorded" in err
    (kinds_cut, q_cut), (kinds_full, q_full) = records(cut), records(full)
    assert kinds_cut == kinds_full  # nothing lost, nothing doubled, in the same order
    np.testing.assert_array_equal(q_cut[:3], q_full[:3])  # the kept records, untouched
    np.testing.assert_allclose(q_cut, q_full, rtol=0, atol=COUNT_DEG + 1e-9)  # the same poses
    resumed = json.loads(out)["length"]["calibrated"]
    assert resumed["n"] == 9
    assert resumed["max_abs_mm"] == pytest.approx(
        emulated["doc"]["length"]["calibrated"]["max_abs_mm"], abs=0.02
    )


def test_one_test_only(tmp_path):
    rc, out, err = run(
        "--emulate",
        "--yes",
        "--test",
        "spat",
        "--places",
        "1",
        "--articulations",
        "3",
        "--calibration",
        "preset:paper-true",
        "--session",
        str(tmp_path / "s.jsonl"),
        "--json",
    )
    assert rc == 0, err
    doc = json.loads(out)
    assert doc["length"] == {} and doc["spat"]["calibrated"]["n"] == 3
    assert "Length test" not in err
    assert read_session(tmp_path / "s.jsonl").insertions == {}


def test_refusals_name_what_is_wrong(emulated, tmp_path):
    rc, _, err = run("--port", "/dev/null", "--yes")
    assert rc == 2 and "--calibration CAL" in err
    rc, _, err = run("--yes")
    assert rc == 2 and "--port URL" in err
    rc, _, err = run("--emulate", "--yes", "--articulations", "1")
    assert rc == 2 and "--articulations: at least 2, got 1" in err
    rc, _, err = run("--emulate", "--yes", "--calibration", str(tmp_path / "missing.json"))
    assert rc == 2 and "missing.json" in err
    rc, _, err = run("--emulate", "--yes", "--calibration", "preset:nonesuch")
    assert rc == 2 and "no preset named 'nonesuch'" in err
    taken = emulated["session"]
    before = taken.read_bytes()
    rc, _, err = run(
        "--emulate", "--yes", "--calibration", "preset:paper-true", "--session", str(taken)
    )
    assert rc == 2 and f"continue it with --resume {taken}" in err
    assert taken.read_bytes() == before  # and left as it was
    part = tmp_path / "part.jsonl"
    part.write_text("".join(emulated["session"].read_text().splitlines(keepends=True)[:5]))
    rc, _, err = run("--resume", str(part), "--calibration", "preset:paper-true")
    assert rc == 2 and "is not complete" in err and "location 2, hole 0 is next" in err
    rc, _, err = run("--emulate", "--yes", "--resume", str(part), "--seed", "7")
    assert rc == 2 and "planned with --seed 1, not 7" in err
    other = tmp_path / "other.jsonl"
    head, *rest = part.read_text().splitlines(keepends=True)
    doc = json.loads(head)
    doc["arm"]["serial"] = "12345"
    other.write_text(json.dumps(doc) + "\n" + "".join(rest))
    rc, _, err = run(
        "--emulate", "--yes", "--resume", str(other), "--calibration", "preset:paper-true"
    )
    assert rc == 2 and "belongs to the arm with serial 12345" in err


# ------------------------------------------------------- the flow's pieces alone
def test_implausible_readings_are_rejected_and_spat_undo_is_recorded(emulated, tmp_path):
    src = read_session(emulated["session"])
    plan = VerificationPlan.from_json(src.header.meta["plan"])
    steps = make_steps(plan, ("length", "spat"))
    path = tmp_path / "flow.jsonl"
    writer = SessionWriter.create(path, hole_distance_mm=40.05, bounds_mm=(39.8, 40.2))
    nominal = read_calibration(
        emulated["session"].parent / "simulated-calibration" / "calibration.json"
    )
    args = build_parser().parse_args(["verify", "--emulate", "--max-distance-error", "3"])
    flow = verification_flow(args, Display(io.StringIO()))
    flow.writer, flow.nominal, flow.plan, flow.steps = writer, nominal, plan, steps
    spat_steps = [s for s in steps if isinstance(s, SpatStep)]
    first, second = spat_steps[0], spat_steps[1]
    good = src.spat[(0, 1)]
    ins = Insertion(tuple(src.spat[(0, 0)].joint_deg), (0.0,) * 5, 20, 0.0, 0)
    assert flow.check(first, ins, writer.session) is None  # nothing to compare with yet
    writer.spat(place=0, articulation=0, joint_deg=ins.joint_deg, joint_std_deg=[0] * 5, samples=20)
    far = Insertion(tuple(src.spat[(1, 0)].joint_deg), (0.0,) * 5, 20, 0.0, 0)  # the other place
    reason = flow.check(second, far, writer.session)
    assert reason is not None and "implausible" in reason and "same seat" in reason
    near = Insertion(tuple(good.joint_deg), (0.0,) * 5, 20, 0.0, 0)
    assert flow.check(second, near, writer.session) is None
    # a hole-1 reading of another location makes an implausible pair with this hole 0
    hole0 = src.insertions[(0, 0)]
    writer.insertion(
        location=0, hole=0, joint_deg=hole0.joint_deg, joint_std_deg=[0] * 5, samples=9
    )
    wrong = Insertion(tuple(src.insertions[(3, 1)].joint_deg), (0.0,) * 5, 20, 0.0, 0)
    reason = flow.check(steps[1], wrong, writer.session)
    assert reason is not None and "holes come out" in reason
    # the guide's own undo (the other pedal) cancels the latest SPAT record by name
    guide = Guide(None, writer, Display(io.StringIO()), HumanOperator())  # type: ignore[arg-type]
    outcome = guide.undo(make_steps(plan, ("spat",)))
    assert outcome.kind == "undone"
    assert outcome.message == "undone: articulation test place 0, articulation 0"
    writer.close()
    s = read_session(path)
    assert s.spat == {} and (0, 0) in s.insertions
    assert first.done_in(s) is False and steps[0].done_in(s) is True


def test_sigkill_mid_run_then_resume_loses_and_doubles_nothing(tmp_path):
    """A real process killed with SIGKILL while it records; --resume finishes the session."""
    session = tmp_path / "killed.jsonl"
    argv = [
        sys.executable,
        "-m",
        "idcmm.daemon",
        "verify",
        "--emulate",
        "--yes",
        "--seed",
        "3",
        "--locations",
        "2",
        "--places",
        "1",
        "--articulations",
        "3",
        "--calibration",
        "preset:paper-true",
        "--session",
        str(session),
    ]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and proc.poll() is None:
            if session.exists() and len(session.read_bytes().splitlines()) >= 1 + 3:
                break
            time.sleep(0.01)
        assert proc.poll() is None, "the run ended before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    kept = session.read_bytes()
    n_kept = len(read_session(session).log)
    assert 3 <= n_kept < 7
    rc, _, err = run(
        "--emulate", "--yes", "--resume", str(session), "--calibration", "preset:paper-true"
    )
    assert rc == 0, err
    assert session.read_bytes().startswith(kept[: kept.rfind(b"\n") + 1])  # what was kept, kept
    s = read_session(session)
    kinds, _ = records(session)
    assert [(r["kind"], r.get("location", r.get("place"))) for r in kinds] == [
        ("insertion", 0),
        ("insertion", 0),
        ("insertion", 1),
        ("insertion", 1),
        ("spat", 0),
        ("spat", 0),
        ("spat", 0),
    ]
    assert s.complete_locations() == [0, 1] and sorted(s.spat) == [(0, 0), (0, 1), (0, 2)]
