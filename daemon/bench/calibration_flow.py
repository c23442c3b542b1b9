"""The guided calibration behind ``idcmmd calibrate``, from the arm to the daemon.

The bench workflow (:class:`~idcmm.daemon.bench.workflow.Workflow`) with these steps:

1. repeatability: one placement measured ``--repeats`` times, returning to
   the home rest in between, so the solver knows the noise;
2. training and validation locations, in the order of the plan
   (:func:`idcmm.calibration.planning.design.make_plan`): where the cuboid goes, which
   wrist posture, hole 0, hole 1 — each checked at the prompt;
3. the cone seat (unless ``--no-articulation``): places on both heights
   chosen for identifiability (:func:`idcmm.calibration.planning.articulations.plan_cone_seats`),
   the stylus swung through articulations at each (tilted in several
   directions, both wrist postures), recorded as the session's ``spat``
   records — the only step that tilts the stylus, so the only one that sees
   the tip offset along it (``hz``);
4. solve once while the arm is connected: records the robust solve leaves out
   as gross errors are named and, if the operator agrees, taken again
   (:meth:`CalibrationFlow.retake`, one round);
5. solve with the default method, as ``idcmmd calibrate solve`` does, print
   the report, write the calibration; ``--install`` puts it where the daemon
   reads it.

``--emulate`` runs the same flow against an emulated arm (nominal Table 1 in
its EEPROM, true Table 2 in its joints) whose virtual operator does what the
prompts say.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from idcmm.calibration.files import write_calibration
from idcmm.calibration.fixture import describe_placement
from idcmm.calibration.planning.design import condition_number, location_jacobians
from idcmm.calibration.session import SessionWriter
from idcmm.daemon.bench.arms import ArmSource
from idcmm.daemon.bench.budget import Budgeted, fit_budget
from idcmm.daemon.bench.calibration_plan import (
    TOOL,
    CalibrationPlan,
    check_counts,
    in_plan,
    make_steps,
    new_session,
    resumed_plan,
)
from idcmm.daemon.bench.display import Display
from idcmm.daemon.bench.engine import Outcome, OutcomeKind, Phase, retract
from idcmm.daemon.bench.errors import GuideError
from idcmm.daemon.bench.install import check_installable, install, install_target
from idcmm.daemon.bench.operators import SOLVE_RETAKE_REASON, touched
from idcmm.daemon.bench.options import CalibrateOptions, InstallOptions, Remembered
from idcmm.daemon.bench.running import ARM_PARAMETERS
from idcmm.daemon.bench.steps import SpatStep, Step, StepKind
from idcmm.daemon.bench.targets import EarlyStop, Prediction, hole_prediction, seat_prediction
from idcmm.daemon.bench.workflow import Workflow, command_line
from idcmm.daemon.outputs import check_output, keep_backup
from idcmm.driver.arm import ArmInfo

log = logging.getLogger(__name__)

#: What a calibration without the cone seat cannot see (said in its report).
UNSEEN_WITHOUT_ARTICULATION = (
    "no cone-seat articulations (--no-articulation): the stylus never tilted, so the tip "
    "offset along the stylus (hz) stays at its nominal value and how the tip offset trades "
    "against the wrist offsets is not observed; points taken with a tilted stylus keep "
    "those errors (idcmmd verify's articulation test shows them)"
)

__all__ = ["CalibrationFlow", "solve_and_report"]


def _cond(c: float) -> str:
    return "∞ (more locations needed)" if not np.isfinite(c) else f"{c:.3g}"


class CalibrationFlow(Workflow):
    """``idcmmd calibrate``'s guided run: repeats, hole pairs, cone seat, solve, install."""

    tool = TOOL
    noun = "insertions"
    folder_prefix = "idcmm-calibrate-"
    file_prefix = "session-"
    check_free = ARM_PARAMETERS

    def __init__(self, opts: CalibrateOptions, source: ArmSource, display: Display) -> None:
        self.opts = opts
        super().__init__(opts.bench, source, display)
        self.cal: CalibrationPlan | None = None
        self.out: Path | None = None
        self.nominal_path: Path | None = None
        self.stops: list[EarlyStop | None] = []
        #: The records the solve left out and this run measured again (:meth:`retake`).
        self.retaken: list[str] = []
        #: The design fitted to ``--bench-minutes`` (a new session's; :meth:`check_args`).
        self.budget: Budgeted | None = None

    def given(self) -> Remembered:
        i = self.opts.install
        return Remembered(
            out=self.opts.out, install=i.install, install_to=i.install_to, config=i.config
        )

    @property
    def plan(self) -> Any:
        assert self.cal is not None
        return self.cal.plan

    @property
    def cone_seats(self) -> tuple[Any, ...]:
        return self.cal.cone_seats if self.cal is not None else ()

    @property
    def held_out_places(self) -> tuple[int, ...]:
        return self.cal.held_out_places if self.cal is not None else ()

    @property
    def plate_mm(self) -> float:
        return float(self.plan.heights_mm[0])

    @property
    def installing(self) -> bool:
        return self.remembered.install

    def install_path(self) -> Path:
        r = self.remembered
        opts = InstallOptions(
            install=r.install,
            install_to=r.install_to,
            config=r.config,
            reload_pid=self.opts.install.reload_pid,
        )
        assert self.source is not None
        return install_target(opts, own=self.source.own_calibration)

    # ----------------------------------------------------------------- checks
    def check_args(self) -> None:
        check_counts(self.opts)
        if not self.opts.bench.resume:  # a resumed session's plan is in its header
            self.budget = fit_budget(self.opts)
            self.opts = self.budget.apply(self.opts)
        super().check_args()

    def prepare(self) -> None:
        assert self.session_path is not None
        if self.opts.no_solve:
            return
        self.out = Path(self.remembered.out) if self.remembered.out else self.default_out()
        check_output("--out", self.out, overwrite=True)
        if self.installing:
            check_installable(self.install_path())

    def default_out(self) -> Path:
        assert self.session_path is not None
        return self.workdir / (self.session_path.stem + "-calibration.json")

    # ---------------------------------------------------------------- session
    def open_session(self, path: Path, identity: dict[str, str]) -> SessionWriter:
        assert self.nominal is not None
        if self.options.resume:
            writer = SessionWriter.resume(path)
            self.refuse_other_arm(writer, identity)
            self.cal = resumed_plan(self.opts, writer, self.nominal)
        else:
            writer, self.cal = new_session(
                self.opts,
                path,
                identity,
                self.nominal,
                self.planning_model(),
                seed=self.seed,
                remembered=self.remembered,
                emulated=self.true_model is not None,
                counts_per_rev=self.counts_per_rev,
                budget=self.budget,
            )
        self._keep_nominal(path)
        return writer

    def _keep_nominal(self, session_path: Path) -> None:
        """The nominal model as a file beside the session (what ``calibrate solve`` needs)."""
        if self.options.nominal:
            self.nominal_path = Path(self.options.nominal)
            return
        assert self.nominal is not None
        self.nominal_path = session_path.with_name(session_path.stem + "-nominal.json")
        write_calibration(self.nominal, self.nominal_path)

    def make_steps(self) -> list[Step]:
        assert self.cal is not None
        return make_steps(self.cal)

    def phases(self) -> list[Phase]:
        """Repeats; training locations; validation; training places; held-out places. The
        training parts stop early once their targets are met (:mod:`.targets`)."""
        steps = self.steps
        repeats = [s for s in steps if s.kind is StepKind.REPEAT]
        holes = [s for s in steps if s.kind is StepKind.INSERTION]
        seats = [s for s in steps if isinstance(s, SpatStep)]
        parts: list[list[Step]] = [
            [s for s in holes if not s.validation],
            [s for s in holes if s.validation],
            [s for s in seats if not s.validation],
            [s for s in seats if s.validation],
        ]
        later = [[s for part in parts[k + 1 :] for s in part] for k in range(len(parts))]
        session = self.session
        for k in (0, 2):  # a resumed session that went on to a later part stopped this one
            if any(s.done_in(session) for s in later[k]):
                self._skip([s for s in parts[k] if not touched(session, s)])
                parts[k] = [s for s in parts[k] if touched(session, s)]
        o = self.opts
        self.stops = [
            self._stop(parts[0], o.target_hole_mm, self._hole_prediction),
            self._stop(parts[2], o.target_articulation_mm, self._seat_prediction),
        ]
        return [
            Phase(repeats, self.repeatability_line),
            Phase(parts[0], stop=self.stops[0]),
            Phase(parts[1]),
            Phase(parts[2], stop=self.stops[1]),
            Phase(parts[3]),
        ]

    def _stop(
        self,
        part: list[Step],
        target: float | None,
        predict: Callable[[float], Prediction | None],
    ) -> EarlyStop | None:
        if target is None:
            return None
        session, display = (lambda: self.session), self.display
        return EarlyStop(part, session, lambda: predict(target), display, self._skip)

    def _hole_prediction(self, target: float) -> Prediction | None:
        assert self.checks.fit is not None
        return hole_prediction(self.checks.fit, self.session, target)

    def _seat_prediction(self, target: float) -> Prediction | None:
        assert self.checks.fit is not None
        training = [p for p in range(len(self.cone_seats)) if p not in self.held_out_places]
        return seat_prediction(self.checks.fit, self.session, training, target)

    def _skip(self, left: list[Step]) -> None:
        """Take steps an early stop left out of the plan (:meth:`steps_left` then ends)."""
        gone = {s.index for s in left}
        self.steps = [s for s in self.steps if s.index not in gone]

    def bench_json(self) -> dict[str, Any] | None:
        doc = super().bench_json()
        if doc is not None:
            doc["stopped_early"] = self.stopped_early()
            doc["retaken_after_solve"] = list(self.retaken)
            doc["budget"] = self.session.header.meta.get("budget")
        return doc

    def stopped_early(self) -> list[dict[str, Any]]:
        """What each early stop of this run found (the ``--json`` report's ``bench``)."""
        out = []
        for stop in self.stops:
            if stop is not None and stop.reached is not None:
                r = stop.reached
                out.append({"what": r.what, "after": r.after, "predicted_mm": r.predicted_mm,
                            "noise_mm": r.floor_mm, "target_mm": r.target_mm})  # fmt: skip
        return out

    def describe_arm(self, info: ArmInfo) -> str:
        return (
            f"arm: {info.product_name} {info.model_name} serial {info.serial} ({info.version}), "
            f"counts/rev {list(info.counts_per_rev)}"
        )

    def plan_line(self) -> str:
        plan = self.plan
        heights = plan.heights_mm
        text = (
            f"plan: {len(plan.training)} training + {len(plan.validation)} validation locations "
            f"on {len(heights)} height(s) {list(heights)} mm, wrist alternately turned over; "
            f"predicted condition number {_cond(plan.predicted_condition[-1])} over "
            f"{len(plan.identifiable)} identifiable parameters"
        )
        if self.cone_seats:
            n = len(self.cone_seats[0].articulations)
            held = len(self.held_out_places)
            text += (
                f"; then the cone seat at {len(self.cone_seats) - held} places + {held} held out"
                f" × {n} articulations (stylus tilted, both wrist postures)"
            )
        else:
            text += "; no cone seat (--no-articulation)"
        said = self.budget.describe() if self.budget is not None else self._budget_said()
        return text + (f"\n{said}" if said else "")

    def _budget_said(self) -> str | None:
        """What a resumed session's header says its budget took (``None``: nothing)."""
        if self.writer is None:
            return None
        said = self.session.header.meta.get("budget", {}).get("said")
        return f"{said} (the session's plan)" if isinstance(said, str) else None

    # ---------------------------------------------------------------- prompts
    def prompt(self, step: Step, attempt: int) -> str:
        if isinstance(step, SpatStep):
            return self.spat_prompt(
                step, attempt, places=len(self.cone_seats), plate_mm=self.plate_mm
            )
        again = " (again)" if attempt else ""
        if step.kind is StepKind.REPEAT:
            head = f"Repeatability {step.location + 1}/{self.count(StepKind.REPEAT)}: " + (
                "return the arm to its home rest, then " if step.from_home else ""
            )
            if step.location == 0 and step.hole == 0:
                head += (
                    "place the cuboid "
                    f"{describe_placement(step.placement, plate_mm=self.plate_mm)}; "
                )
            return f"{head}insert in hole {step.hole}, press the pedal{again}"
        plan = self.plan
        k = plan.locations.index(plan.by_location(step.location))
        n_train = len(plan.training)
        if step.validation:
            head = f"Validation location {k - n_train + 1} of {len(plan.validation)}"
        else:
            head = f"Location {k + 1} of {n_train}"
        where = ""
        if step.hole == 0:
            put = describe_placement(step.placement, plate_mm=self.plate_mm)
            where = f" — place the cuboid {put}"
            if self.count(StepKind.REPEAT) and step.placement is self.steps[0].placement:
                where = f" — the cuboid stays where the repeats had it ({put})"
        return (
            f"{head} (#{step.location}){where}\n  insert in hole {step.hole}, press the pedal"
            f"{again}   [other pedal or 'u': undo]"
        )

    def count(self, kind: StepKind) -> int:
        return sum(1 for s in self.steps if s.kind is kind and s.hole == 0)

    def progress(self, outcome: Outcome) -> str | None:
        session = self.session
        quiet = (OutcomeKind.REFUSED, OutcomeKind.REJECTED, OutcomeKind.NOTHING_TO_UNDO)
        if outcome.kind in quiet or outcome.step is None:
            return None  # the reason is on the line above; nothing changed
        if isinstance(outcome.step, SpatStep):
            total = sum(len(p.articulations) for p in self.cone_seats)
            places = len({p for p, _ in session.spat})
            return f"cone seat: {len(session.spat)}/{total} articulations at {places} place(s)"
        if outcome.kind is OutcomeKind.RECORDED and outcome.step.partner(session) is None:
            return None  # the first hole of a pair changes nothing worth a line
        if outcome.step.kind is StepKind.REPEAT:
            done = len(session.repeat_pairs()[1])
            text = f"repeatability: {done}/{self.count(StepKind.REPEAT)} pairs"
            if self.last_error_mm is not None:
                text += f" · last hole distance {self.last_error_mm:+.3f} mm off D (nominal)"
            return text
        return self.locations_line(outcome)

    def locations_line(self, outcome: Outcome) -> str:
        plan, session = self.plan, self.session
        assert self.nominal is not None
        train = session.complete_locations(validation=False)
        valid = session.complete_locations(validation=True)
        placed = [plan.by_location(loc).placement for loc in train if in_plan(plan, loc)]
        spacer = sum(1 for p in placed if abs(p.height_mm - self.plate_mm) > 1e-6)
        flipped = sum(1 for p in placed if p.wrist_flipped)
        q0, q1, _ = session.pairs(train)
        cond = condition_number(location_jacobians(self.nominal, q0, q1), plan.identifiable)
        text = (
            f"locations {len(train)}/{len(plan.training)} + validation "
            f"{len(valid)}/{len(plan.validation)}"
            f" · plate {len(placed) - spacer}, spacer {spacer}, wrist over {flipped}"
            f" · condition {_cond(cond)} over {len(plan.identifiable)} parameters"
        )
        if self.last_error_mm is not None and outcome.kind is OutcomeKind.RECORDED:
            text += f" · last pair {self.last_error_mm:+.3f} mm off D (nominal)"
        return text

    def repeatability_line(self, display: Display) -> None:
        if self.count(StepKind.REPEAT):
            display.line(self.repeatability())

    def repeatability(self) -> str:
        assert self.nominal is not None
        r0, r1 = self.session.repeat_pairs()
        n = min(len(r0), len(r1))
        if n < 2:
            return "repeatability: fewer than 2 repeated pairs (the solver uses default noise)"
        p0, _ = self.nominal.tip_and_axis(r0[:n])
        p1, _ = self.nominal.tip_and_axis(r1[:n])
        d = np.linalg.norm(p0 - p1, axis=1)
        return (
            f"repeatability: hole distance {d.mean():.4f} mm, standard deviation "
            f"{d.std(ddof=1):.4f} mm over {n} pairs (sets SPSA's C and the noise weights)"
        )

    # --------------------------------------------------------------- re-takes
    def retake(self, take: Callable[[list[Step]], None]) -> None:
        """Solve the finished collection once; if the robust solve left records out as gross
        errors, say which and why, ask, and take their steps again (the same prompts; each
        old reading refused and undone in the session first, so that it counts as a re-take
        and a resume keeps it). One round: :meth:`finish` then solves the session again."""
        if self.opts.no_solve:
            return
        from idcmm.calibration.solver.calibrate import DesignRefused, calibrate_session

        assert self.nominal is not None and self.writer is not None
        try:
            cal = calibrate_session(self.session, self.nominal, seed=0)
        except (DesignRefused, ValueError):
            return  # finish solves again and says why
        named = [(item, self._steps_of(item)) for item in cal.outliers]
        named = [(item, steps) for item, steps in named if steps]
        if not named:
            return
        for item, _ in named:
            self.display.line(f"{item['record']} stands out ({item['score']:.1f} σ{_off(item)}): "
                              "the solve left it out of the fit as a gross error")  # fmt: skip
        if not self.display.ask("re-measure now?", True):
            return
        for item, steps in named:
            reason = f"{SOLVE_RETAKE_REASON} ({item['score']:.1f} σ): re-measured"
            retract(self.writer, steps, reason)
            self.retaken.append(item["record"])
        take([s for _, steps in named for s in steps])
        self.display.line(f"re-measured {len(named)}: {', '.join(self.retaken)}; solving again")

    def _steps_of(self, item: dict[str, Any]) -> list[Step]:
        """The steps that measure an excluded record again: both holes of a location's pair,
        or one articulation of a cone-seat place."""
        if item.get("kind") == "articulation":
            at = (int(item["place"]), int(item["articulation"]))
            return [s for s in self.steps if isinstance(s, SpatStep) and (s.location, s.hole) == at]
        loc = int(item["location"])
        return [s for s in self.steps if s.kind is StepKind.INSERTION and s.location == loc]

    # ----------------------------------------------------------------- finish
    def finish(self) -> int:
        assert self.session_path is not None and self.nominal is not None
        if self.opts.no_solve:
            self.display.line(
                f"session complete: solve it with `{self.finish_command(with_out=False)}`"
            )
            return 0
        assert self.out is not None
        cal = solve_and_report(
            self.session_path,
            self.nominal,
            self.out,
            self.display,
            as_json=self.options.json,
            arm_flag=self.arm_flag,
            bench=self.bench_json(),
        )
        if not self.session.spat:
            self.display.line(UNSEEN_WITHOUT_ARTICULATION)
        if self.installing:
            target = self.install_path()
            if not install(cal, target, self.display, reload_pid=self.opts.install.reload_pid):
                return 1
        return 0

    def finish_command(self, *, with_out: bool = True) -> str:
        out = self.out or self.default_out()
        return command_line(
            "idcmmd", "calibrate", "solve", self.session_path,
            "--nominal", self.nominal_path or "NOMINAL.json",
            *(("--out", out) if with_out else ("--out", "CAL.json")),
        )  # fmt: skip


def _off(item: dict[str, Any]) -> str:
    """What an excluded record is off by, as the solve saw it (empty if it does not say)."""
    if "distance_residual_mm" in item:
        return f", hole distance {item['distance_residual_mm']:+.2f} mm off"
    if "tip_deviation_mm" in item:
        return f", tip {item['tip_deviation_mm']:.2f} mm from the place's others"
    return ""


# ----------------------------------------------------------------- solve, report
def solve_and_report(
    session_path: Path,
    nominal: Any,
    out: Path,
    display: Display,
    *,
    as_json: bool,
    arm_flag: str = "--port URL",
    bench: dict[str, Any] | None = None,
) -> Any:
    """Solve the recorded session exactly as ``idcmmd calibrate solve`` does and report.

    Writes ``out`` only for an accepted calibration (converged, consistent and
    better than the nominal on the held-out records; else :class:`GuideError`
    with the reason). With ``as_json`` the JSON report alone goes to standard
    output (the progress display is then on standard error). The records left
    out as gross errors are named with the command that measures them again.
    ``bench`` (the flow's bench time, refusals and mistakes) is the JSON report's
    ``bench`` section.
    """
    from idcmm.calibration.session import read_session
    from idcmm.calibration.solver.calibrate import DesignRefused, calibrate_session
    from idcmm.calibration.solver.report import format_table, report_json

    session = read_session(session_path)
    try:
        cal = calibrate_session(session, nominal, seed=0)
    except DesignRefused as exc:
        raise GuideError(f"{exc}; {out} not written") from None
    if as_json:
        doc = json.loads(report_json(cal))
        if bench is not None:
            doc["bench"] = bench
        print(json.dumps(doc, indent=2), flush=True)
    else:
        display.line(format_table(cal))
    for item in cal.outliers:
        command = item["command"].replace("--port URL", arm_flag).replace("--emulate", arm_flag)
        display.line(
            f"{item['record']} stands out ({item['score']:.1f} σ, left out of the fit): "
            f"re-measure it? {command}"
        )
    refused = cal.refusal()
    if refused:  # no calibration at --out that a script could take for one
        raise GuideError(f"{refused}; {out} not written")
    keep_backup(out)
    write_calibration(cal.model, out)
    display.line(f"calibration written to {out}")
    return cal
