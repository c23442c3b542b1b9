"""The guided calibration's cone-seat step (issue 11 item 2), on the emulated arm over a real pty.

The articulations are checked against the emulated arm's *true* model: every
articulation at one place must put the true tip at one point (within the
seating noise), which the nominal model does not do — so the readings are
the seat's, not a copy of the plan's angles.
"""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from idcmm.calibration.files import read_calibration
from idcmm.calibration.fixture import SpatPlace
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import read_session
from idcmm.daemon.bench.calibration_flow import UNSEEN_WITHOUT_ARTICULATION
from idcmm.daemon.bench.display import Display
from idcmm.daemon.bench.errors import GuideError
from idcmm.daemon.bench.operators import EmulatedOperator
from idcmm.daemon.bench.steps import SpatStep, Step
from idcmm.daemon.cli import build_parser
from idcmm.daemon.commands.calibrate import guided_flow

#: Two hole locations, then 2 places × 4 articulations (none held out).
HOLES = ["--repeats", "0", "--locations", "2", "--validation", "0"]
CONE = ["--cone-places", "2", "--articulations", "4", "--cone-held-out", "0"]


def parse(*argv: str):
    return build_parser().parse_args(["calibrate", "--emulate", "--yes", *argv])


def run(args, hook=None) -> tuple[int, str]:
    out = io.StringIO()
    code = guided_flow(args, Display(out, assume_yes=True), wrap=hook).run()
    return code, out.getvalue()


def spreads(model_name: str, session) -> list[float]:
    """Largest distance of a place's tips from their mean, per place (mm)."""
    model = load_preset(model_name)
    out = []
    for _, q in session.spat_readings().values():
        tips, _ = model.tip_and_axis(q)
        out.append(float(np.linalg.norm(tips - tips.mean(axis=0), axis=1).max()))
    return out


class SeatMistakes:
    """Emulated operator that seats one articulation 10° of joint 1 away from the seat, and
    presses undo once at another articulation (each once, then does it right)."""

    def __init__(self, inner: EmulatedOperator, *, wrong_seat: int, undo: int) -> None:
        self.inner, self.wrong_seat, self.undo = inner, wrong_seat, undo
        self.done: list[str] = []

    def go_home(self) -> None:
        self.inner.go_home()

    def perform(self, step: Step, attempt: int) -> None:
        if isinstance(step, SpatStep) and attempt == 0:
            if step.index == self.wrong_seat:
                self.inner.go_to(step.gamma_deg + np.array([10.0, 0.0, 0.0, 0.0, 0.0]))
                self.done.append("wrong_seat")
                return
            if step.index == self.undo:
                self.inner.press_undo()
                self.done.append("undo")
                return
        self.inner.perform(step, attempt)


def test_cone_seat_collects_articulations_that_meet_at_one_point_on_both_heights(tmp_path):
    path = tmp_path / "s.jsonl"
    code, text = run(parse(*HOLES, *CONE, "--no-solve", "--session", str(path)))
    assert code == 0, text
    s = read_session(path)
    assert sorted(s.spat) == [(p, a) for p in range(2) for a in range(4)]
    assert len(s.complete_locations()) == 2  # the hole pairs come first, as before
    seats = [SpatPlace.from_json(p) for p in s.header.meta["cone_seats"]]
    assert s.header.meta["articulation"] is True
    assert sorted(p.point_mm[2] for p in seats) == [30.0, 80.0]  # plate and spacer block
    # articulations tilt the stylus (the holes never do) and turn the wrist over
    arts = [a for p in seats for a in p.articulations]
    assert max(a.tilt_deg for a in arts) > 15.0
    assert {a.wrist_flipped for a in arts} == {True, False}
    # one point per place under the true arm (seating noise ~0.1 mm), not under the nominal
    assert max(spreads("paper-true", s)) < 0.3
    assert min(spreads("paper-nominal", s)) > 1.0
    assert "Cone seat, place 1 of 2 — put the conical seat" in text
    assert "cone seat: 8/8 articulations at 2 place(s)" in text
    assert "0 of 12 insertions already recorded" in text


def test_a_wrong_seat_is_refused_and_an_undo_is_recorded_and_retaken(tmp_path):
    path = tmp_path / "s.jsonl"
    hooks: list[SeatMistakes] = []

    def hook(op):
        # steps 0-3 are the hole pairs, 4-7 place 0, 8-11 place 1
        hooks.append(SeatMistakes(op, wrong_seat=6, undo=9))
        return hooks[0]

    code, text = run(parse(*HOLES, *CONE, "--no-solve", "--session", str(path)), hook)
    assert code == 0, text
    assert hooks[0].done == ["wrong_seat", "undo"]
    assert "is it in the same seat? Seat it again" in text
    assert "undone: cone seat place 1, articulation 0" in text
    s = read_session(path)
    kinds = [r.kind for r in s.log]
    assert kinds.count("undo") == 1 and kinds.count("spat") == 9  # one taken twice
    undo = s.log[kinds.index("undo")]
    assert (undo.undo, undo.location, undo.articulation) == ("spat", 1, 0)
    assert sorted(s.spat) == [(p, a) for p in range(2) for a in range(4)]
    assert max(spreads("paper-true", s)) < 0.3  # the refused reading is not in the session


def test_interrupted_in_the_cone_seat_resumes_to_the_same_session(tmp_path):
    ref = tmp_path / "ref.jsonl"
    assert run(parse(*HOLES, *CONE, "--no-solve", "--session", str(ref), "--seed", "3"))[0] == 0

    class Interrupt:
        def __init__(self, inner: EmulatedOperator) -> None:
            self.inner = inner

        def go_home(self) -> None:
            self.inner.go_home()

        def perform(self, step: Step, attempt: int) -> None:
            if isinstance(step, SpatStep) and (step.location, step.hole) == (1, 1):
                raise KeyboardInterrupt
            self.inner.perform(step, attempt)

    path = tmp_path / "cut.jsonl"
    with pytest.raises(KeyboardInterrupt):
        run(parse(*HOLES, *CONE, "--no-solve", "--session", str(path), "--seed", "3"), Interrupt)
    assert sorted(read_session(path).spat) == [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0)]
    code, text = run(parse("--resume", str(path), "--no-solve"))
    assert code == 0, text
    assert "9 of 12 insertions already recorded" in text
    strip = ("t", "created", "samples")

    def records(p):
        return [
            {k: v for k, v in json.loads(line).items() if k not in strip}
            for line in p.read_text().splitlines()
        ]

    assert records(path) == records(ref)


def test_no_articulation_keeps_holes_only_and_the_report_says_what_is_unseen(tmp_path):
    path = tmp_path / "s.jsonl"
    # 10 locations: with holes only, 8 leave d2 unseen and the design is refused (issue 18)
    argv = ["--repeats", "2", "--locations", "10", "--validation", "2", "--session", str(path)]
    code, text = run(parse(*argv, "--no-articulation"))
    s = read_session(path)
    assert s.spat == {} and s.header.meta["articulation"] is False
    assert "no cone seat (--no-articulation)" in text
    assert UNSEEN_WITHOUT_ARTICULATION in text
    assert "hz" in UNSEEN_WITHOUT_ARTICULATION
    assert code == 0, text


def test_held_out_places_are_never_trained_on_and_give_the_held_out_spread(tmp_path):
    path = tmp_path / "s.jsonl"
    holes = ["--repeats", "2", "--locations", "8", "--validation", "2"]
    cone = ["--cone-places", "2", "--cone-held-out", "1", "--articulations", "4"]
    out = tmp_path / "cal.json"
    code, text = run(parse(*holes, *cone, "--session", str(path), "--out", str(out), "--json"))
    assert code == 0, text
    s = read_session(path)
    assert s.header.meta["held_out_places"] == [2]
    assert sorted({p for p, _ in s.spat}) == [0, 1, 2]
    assert "Articulation test, place 3 of 3" in text  # the held-out place is prompted as a test
    # Solving the session with the held-out place's records removed gives the same
    # calibration: the place was never trained on.
    lines = path.read_text().splitlines()
    kept = [lines[0]] + [
        line for line in lines[1:] if not (json.loads(line).get("kind") == "spat"
                                           and json.loads(line)["place"] == 2)
    ]  # fmt: skip
    alone = tmp_path / "without-held-out.jsonl"
    alone.write_text("\n".join(kept) + "\n")
    from idcmm.calibration.solver.calibrate import calibrate_session
    from idcmm.calibration.solver.fit import FitOptions, Method

    nominal = read_calibration(tmp_path / "s-nominal.json")
    without = calibrate_session(
        read_session(alone), nominal, FitOptions(method=Method.SPSA_LM), seed=0
    )
    guided = read_calibration(out)
    assert np.allclose(guided.to_vector(), without.model.to_vector(), atol=1e-9, rtol=0)
    # and the held-out place is what the report's before/after articulation figures are on
    again = calibrate_session(s, nominal, FitOptions(method=Method.SPSA_LM), seed=0)
    assert again.articulation_after is not None and again.articulation_after["places"] == 1
    assert again.articulation_after["max_mm"] < again.articulation_before["max_mm"]


def test_remeasure_articulation_on_resume_takes_that_record_again(tmp_path):
    """The command the solve names for a cone-seat outlier (issue 18) undoes and re-takes it."""
    path = tmp_path / "s.jsonl"
    code, text = run(parse(*HOLES, *CONE, "--no-solve", "--session", str(path)))
    assert code == 0, text
    before = read_session(path)
    n = len(before.log)
    code, text = run(parse("--resume", str(path), "--remeasure-articulation", "1:2", "--no-solve"))
    assert code == 0, text
    s = read_session(path)
    tail = [(r.kind, getattr(r, "undo", None)) for r in s.log[n:]]
    assert tail == [("undo", "spat"), ("spat", None)]
    assert s.spat[(1, 2)].t > before.spat[(1, 2)].t  # a new record (the emulated seat repeats)
    assert set(s.spat) == set(before.spat)
    with pytest.raises(GuideError, match="place 1 has no articulation 9"):
        run(parse("--resume", str(path), "--remeasure-articulation", "1:9", "--no-solve"))
    with pytest.raises(GuideError, match="place:articulation"):
        run(parse("--resume", str(path), "--remeasure-articulation", "1-2", "--no-solve"))
    with pytest.raises(GuideError, match="needs --resume"):
        run(parse("--session", str(tmp_path / "n.jsonl"), "--remeasure-articulation", "0:0"))
