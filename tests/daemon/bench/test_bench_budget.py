"""The bench-time budget (issue 18): ``--repeats 16`` plans within 20 minutes with the
default options, never below what the solve needs; an option given over the budget is
refused in one line; a resumed session replays the trimmed plan from its header.

The expected minutes are counted here by hand from the issue's time model (20 s a cuboid
placement, 6 s an insertion, 20 s a seat placement, 5 s an articulation), independently of
the budget's own count, and the planned steps are checked against them.
"""

from __future__ import annotations

import contextlib
import io

import pytest

from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import read_session
from idcmm.calibration.solver.calibrate import minimum_locations
from idcmm.daemon.bench.calibration_plan import make_steps, new_session
from idcmm.daemon.bench.display import Display
from idcmm.daemon.bench.errors import GuideError
from idcmm.daemon.bench.operators import Operator
from idcmm.daemon.bench.options import Remembered
from idcmm.daemon.bench.steps import Step
from idcmm.daemon.bench.timing import work_planned
from idcmm.daemon.cli import build_parser, main
from idcmm.daemon.commands.calibrate import guided_flow


def minutes(locations: int, validation: int, repeats: int, places: int, arts: int) -> float:
    """By hand: one placement a location (the repeats are at the first location's), two
    insertions a pair, one seat placement a place, one articulation a posture."""
    seconds = (
        20.0 * (locations + validation)
        + 6.0 * 2 * (locations + validation + repeats)
        + 20.0 * places
        + 5.0 * places * arts
    )
    return seconds / 60


def planned(*argv: str):
    """The flow's options once its arguments are checked (the budget applied)."""
    args = build_parser().parse_args(["calibrate", "--emulate", "--yes", *argv])
    flow = guided_flow(args, Display(io.StringIO(), assume_yes=True))
    flow.check_args()
    return flow


@pytest.mark.parametrize("repeats", [None, "4", "8", "16"])
def test_the_default_design_fits_20_minutes_with_any_repeats(tmp_path, repeats):
    flow = planned(*(["--repeats", repeats] if repeats else []))
    o = flow.opts
    assert o.repeats == int(repeats or 8)  # given: never trimmed
    assert (o.locations, o.cone_places, o.articulations) == (18, 6, 6)  # training kept whole
    if repeats == "16":  # 21.1 min asked: the proof loses a held-out place and a location
        assert minutes(18, 3, 16, 8, 6) == pytest.approx(21.07, abs=0.01)
        assert (o.validation, o.cone_held_out) == (2, 1)
        said = flow.budget.describe()
        assert said == (
            "bench-time budget: the design asked for (--repeats 16) plans 21.1 min, over "
            "--bench-minutes 20; 1 held-out cone-seat place and 1 validation location fewer "
            "keep it to 19.7 min (--bench-minutes 22 keeps the full design)"
        )
    else:
        assert (o.validation, o.cone_held_out) == (3, 2) and flow.budget.describe() is None
    places = o.cone_places + o.cone_held_out
    expected = minutes(o.locations, o.validation, o.repeats, places, o.articulations)
    assert expected <= 20.0
    nominal = load_preset("paper-nominal")
    writer, cal = new_session(
        o, tmp_path / "s.jsonl", {"serial": "X"}, nominal, nominal,
        seed=0, remembered=Remembered(), emulated=True, budget=flow.budget,
    )  # fmt: skip
    writer.close()
    work = work_planned(make_steps(cal))
    assert work.seconds() / 60 == pytest.approx(expected)
    assert work.placements == o.locations + o.validation <= 25
    assert read_session(tmp_path / "s.jsonl").header.meta["budget"]["trimmed"] == (
        {"cone_held_out": 1, "validation": 1} if repeats == "16" else {}
    )


def test_a_small_budget_trims_in_order_and_keeps_what_the_solve_needs():
    o = planned("--bench-minutes", "15").opts
    # every proof and repeat floor reached before training is touched
    assert (o.cone_held_out, o.validation, o.repeats, o.cone_places) == (1, 2, 4, 4)
    assert o.locations == 16
    assert minutes(16, 2, 4, 5, 6) <= 15 < minutes(17, 2, 4, 5, 6)
    o = planned("--repeats", "100", "--bench-minutes", "26.5").opts  # down to the floor
    assert o.locations == minimum_locations(4, 6) == 2
    assert minutes(2, 2, 100, 5, 6) <= 26.5 < minutes(3, 2, 100, 5, 6) + 0.5
    with pytest.raises(GuideError, match=r"lower --repeats or raise --bench-minutes to 27"):
        planned("--repeats", "100", "--bench-minutes", "26")


def run(argv: list[str]) -> tuple[int, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue() + err.getvalue()


def test_an_option_given_over_the_budget_is_refused_in_one_line(tmp_path):
    session = tmp_path / "s.jsonl"
    code, text = run(["calibrate", "--emulate", "--yes", "--locations", "30",
                      "--session", str(session)])  # fmt: skip
    assert code == 2 and not session.exists()
    line = [x for x in text.splitlines() if x.startswith("idcmmd calibrate: ")]
    assert line == [
        "idcmmd calibrate: --bench-minutes 20: the design asked for (--locations 30) with the "
        "defaults at their floors (30 + 2 locations, 4 repeat pairs, 4 + 1 cone-seat places) "
        "plans 22.0 min; lower --locations or raise --bench-minutes to 23"
    ]
    assert 22 < minutes(30, 2, 4, 5, 6) < 23
    code, text = run(["calibrate", "--emulate", "--yes", "--bench-minutes", "5",
                      "--session", str(session)])  # fmt: skip
    assert code == 2 and "raise --bench-minutes to 8" in text and not session.exists()
    with pytest.raises(SystemExit) as exc:  # the parser's own refusal
        run(["calibrate", "--emulate", "--yes", "--bench-minutes", "0"])
    assert exc.value.code == 2
    # the budget given with it, the same design is planned as asked
    assert planned("--locations", "30", "--bench-minutes", "23").opts.locations == 30


class CtrlC:
    """The emulated operator, until the technician presses Ctrl-C at step ``at``."""

    at = 30

    def __init__(self, inner: Operator) -> None:
        self.inner = inner

    def go_home(self) -> None:
        self.inner.go_home()

    def perform(self, step: Step, attempt: int) -> None:
        if step.index == self.at:
            raise KeyboardInterrupt
        self.inner.perform(step, attempt)


@pytest.mark.slow
def test_a_resumed_session_replays_the_trimmed_plan(tmp_path):
    session = tmp_path / "s.jsonl"
    # 13.5 min asked; 11 min: a held-out place, a validation location, 2 training places go
    design = ["--locations", "10", "--repeats", "6", "--articulations", "4", "--no-solve"]
    argv = [*design, "--bench-minutes", "11", "--session", str(session)]
    args = build_parser().parse_args(["calibrate", "--emulate", "--yes", *argv])
    out = io.StringIO()
    assert guided_flow(args, Display(out, assume_yes=True), wrap=CtrlC).execute() == 130
    said = (
        "bench-time budget: the design asked for (--locations 10 --repeats 6 --articulations 4) "
        "plans 13.5 min, over --bench-minutes 11; 1 held-out cone-seat place, 1 validation "
        "location and 2 training cone-seat places fewer keep it to 10.9 min "
        "(--bench-minutes 14 keeps the full design)"
    )
    assert said in out.getvalue()
    assert minutes(10, 3, 6, 8, 4) == pytest.approx(13.5, abs=0.05)
    assert minutes(10, 2, 6, 5, 4) == pytest.approx(10.9, abs=0.05)
    header = read_session(session).header.meta
    assert (header["validation"], len(header["cone_seats"]), header["held_out_places"]) == (
        2, 5, [4])  # fmt: skip
    # resumed with another budget and no design: the header's plan, said as the session's
    code, text = run(["calibrate", "--emulate", "--yes", "--resume", str(session),
                      "--bench-minutes", "30", "--no-solve"])  # fmt: skip
    assert code == 0, text[-3000:]
    assert f"{said} (the session's plan)" in text
    s = read_session(session)
    assert len(s.complete_locations(validation=False)) == 10
    assert len(s.complete_locations(validation=True)) == 2
    assert len(s.repeat_pairs()[1]) == 6
    assert sorted({p for p, _ in s.spat}) == [0, 1, 2, 3, 4] and len(s.spat) == 20
