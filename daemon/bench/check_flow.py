"""``idcmmd check``: the interim check, guided like ``verify`` and judged by its calibration.

The check is a small verification session (:func:`~idcmm.calibration.check.plan_check`:
a few hole pairs of the cuboid, one cone-seat place with its articulations),
always planned from the same seed so that the fixture goes to the same places
every time. Its readings are compared with what the calibration in force
predicts, within the calibration's stated uncertainty
(:func:`~idcmm.calibration.check.evaluate_check`); the first consistent check
of a calibration is also its reference for the positions.

Where its files go: the history (``checks.jsonl``) and the reference
(``check-reference.json``) sit beside the calibration file checked, in the
daemon's state folder (``--history FILE`` moves both). The daemon's status
reads the same history. Only a calibration file that states its covariance
can be checked: a preset states none, and ``verify``'s demonstration
calibration for an emulated arm knows another arm's noise.

:meth:`CheckFlow.run` returns 0 when the arm is consistent with its
calibration, 1 when it has drifted (or the check fails after the collection),
2 for bad input, 130 when interrupted.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import TextIO

from idcmm.calibration.check import (
    CHECK_ARTICULATIONS,
    CHECK_PAIRS,
    CHECK_SEED,
    CheckResult,
    Chi2,
    check_readings,
    evaluate_check,
    plan_digest,
    read_reference,
    write_reference,
)
from idcmm.calibration.check_history import (
    REFERENCE_NAME,
    Verdict,
    append_history,
    find_check,
    history_beside,
    history_problem,
    history_record,
    read_history,
)
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.planning.verification import VerificationPlan
from idcmm.calibration.session import Session, SessionWriter
from idcmm.calibration.uncertainty import NO_COVARIANCE
from idcmm.daemon.bench.arms import ArmSource
from idcmm.daemon.bench.display import Display
from idcmm.daemon.bench.errors import GuideError
from idcmm.daemon.bench.options import Remembered, VerifyOptions
from idcmm.daemon.bench.verification_flow import VerificationFlow, installed_calibration
from idcmm.daemon.bench.workflow import command_line
from idcmm.daemon.outputs import check_output


@dataclass(frozen=True)
class CheckOptions:
    """``idcmmd check``'s run: the verification options of its fixed plan, and its files."""

    verify: VerifyOptions = field(default_factory=VerifyOptions)
    history: str | None = None
    new_reference: bool = False


def check_verify_options(opts: VerifyOptions) -> VerifyOptions:
    """The check's plan in ``verify``'s options: its pairs, one seat, its articulations."""
    return replace(
        opts, test="all", locations=CHECK_PAIRS, places=1, articulations=CHECK_ARTICULATIONS
    )


class CheckFlow(VerificationFlow):
    """The interim check; see the module docstring."""

    tool = "idcmmd check"
    folder_prefix = "idcmm-check-"
    file_prefix = "check-"

    def __init__(
        self, opts: CheckOptions, source: ArmSource | None, display: Display, out: TextIO
    ) -> None:
        self.check_opts = opts
        super().__init__(check_verify_options(opts.verify), source, display, out)

    def given(self) -> Remembered:
        o = self.check_opts
        return replace(super().given(), history=o.history, new_reference=o.new_reference)

    @property
    def plan_seed(self) -> int:
        """The same places every time: a check station."""
        return CHECK_SEED

    def choose_calibration(self, *, own: Path | None, emulated: bool) -> tuple[KinematicModel, str]:
        """The calibration given or installed; never a demonstration one."""
        spec = self.remembered.calibration
        if spec == "simulated" or (
            spec is None and installed_calibration(self.remembered.config, own=own) is None
        ):
            raise GuideError(
                "no calibration to check: none is installed (emulated: idcmmd calibrate "
                "--emulate --yes --install); name one with --calibration CAL"
            )
        return super().choose_calibration(own=own, emulated=emulated)

    def check_decidable(self) -> None:
        """A check compares within the calibration's uncertainty: it must state one. Its
        history and reference must be writable, and the history a history."""
        assert self.calibrated is not None
        model, source = self.calibrated
        if model.covariance is None:
            raise GuideError(
                f"{source}: {NO_COVARIANCE}, and a check compares within it; recalibrate "
                "(idcmmd calibrate --install writes the covariance)"
            )
        flag = "--history" if self.remembered.history else "the history"
        for path in (self.history, self.history.with_name(REFERENCE_NAME)):
            check_output(flag, path, overwrite=True)
        problem = history_problem(self.history)
        if problem is not None:
            raise GuideError(f"{flag} {self.history}: {problem}")

    def open_session(self, path: Path, identity: dict[str, str]) -> SessionWriter:
        writer = super().open_session(path, identity)
        assert self.plan is not None
        try:
            refuse_other_plan(path, self.plan)
        except GuideError:
            writer.close()
            raise
        return writer

    def plan_line(self) -> str:
        plan = self.plan
        assert plan is not None
        return (
            f"plan: {len(plan.length)} hole pairs of the cuboid, one seat place × "
            f"{len(plan.spat[0].articulations)} articulations, the same places every check"
        )

    @property
    def history(self) -> Path:
        """The history file: ``--history`` (given or remembered), else beside the calibration."""
        if self.remembered.history:
            return Path(self.remembered.history)
        assert self.calibrated is not None
        return history_beside(Path(self.calibrated[1]))

    def report(self, session: Session, *, emulated: bool) -> int:
        assert self.calibrated is not None
        model, source = self.calibrated
        try:
            readings = check_readings(session)
            plan = VerificationPlan.from_json(session.header.meta["plan"])
        except (KeyError, TypeError, ValueError) as exc:
            raise GuideError(f"{session.path}: not a complete check session ({exc})") from None
        refuse_other_plan(Path(session.path), plan)
        reference_path = self.history.with_name(REFERENCE_NAME)
        reference = None if self.remembered.new_reference else read_reference(reference_path)
        now = datetime.now(UTC)
        result = evaluate_check(
            readings, model, plan=plan_digest(plan), reference=reference, now=now
        )
        if result.new_reference and result.verdict is Verdict.CONSISTENT:
            write_reference(result.reference, reference_path)  # never a failed check's
        record = history_record(
            result,
            now=now,
            calibration={"digest": model.digest(), "source": source},
            session=str(Path(session.path).resolve()),
            session_created=session.header.created.isoformat(),
        )
        held = find_check(read_history(self.history), record)
        if held is None:
            append_history(self.history, record)
            said = f"history: appended to {self.history}"
        else:
            said = (
                f"history: {self.history} already holds this check (evaluated {held.get('time')}, "
                f"{held.get('verdict')}): not appended again"
            )
        if self.options.json:
            self.out.write(json.dumps(record, indent=2) + "\n")
            self.display.line(said)
        else:
            self.out.write(format_check(result, source=source, history=said) + "\n")
        self.out.flush()
        return 0 if result.verdict is Verdict.CONSISTENT else 1

    def continue_command(self) -> str:
        """The workflow's, and ``--json`` when the report was to be JSON."""
        return super().continue_command() + (" --json" if self.options.json else "")

    def finish_command(self) -> str:
        cal = self.calibrated[1] if self.calibrated else "CAL.json"
        spec = self.remembered.calibration or (cal if Path(cal).exists() else None)
        return command_line(
            "idcmmd", "check", "--resume", self.session_path,
            *(("--calibration", spec) if spec else ()),
            *(("--history", self.remembered.history) if self.remembered.history else ()),
            "--new-reference" if self.remembered.new_reference else None,
            "--json" if self.options.json else None,
        )  # fmt: skip


def refuse_other_plan(path: Path, plan: VerificationPlan) -> None:
    """Refuse a session planned otherwise than a check (``idcmmd verify``'s, say)."""
    shape = (len(plan.length), [len(p.articulations) for p in plan.spat], plan.seed)
    if shape != (CHECK_PAIRS, [CHECK_ARTICULATIONS], CHECK_SEED):
        raise GuideError(
            f"{path}: not a check session ({len(plan.length)} hole pairs, "
            f"{len(plan.spat)} seat places, seed {plan.seed}; a check is {CHECK_PAIRS} pairs "
            f"and one seat place × {CHECK_ARTICULATIONS}, seed {CHECK_SEED}): evaluate a "
            f"verification with idcmmd verify --resume {path}"
        )


def format_check(result: CheckResult, *, source: str, history: str) -> str:
    """The check's report: every figure with its U, the comparisons, the verdict, what to do,
    and ``history``: the line saying what became of the history."""
    ref = result.reference
    lines = [
        f"Interim check of the calibration {source} (digest {ref.calibration_digest})",
        *(f"  {d.describe()}" for d in result.length_errors),
        *(f"  {d.describe()}" for d in result.deviations),
        f"  the figures together: {_chi2_line(result.figures)}",
    ]
    pos = result.positions
    if pos is None:
        lines.append(f"  positions: this check is the reference ({ref.taken})")
    else:
        lines.append(f"  positions against the reference of {ref.taken}: {_chi2_line(pos.all)}")
        lines.append(f"  joint zeros moved since then ({_chi2_line(pos.zeros)}):")
        lines += [f"    {d.describe()}" for d in pos.zero_shifts]
    verdict = result.verdict
    worst = "" if verdict is Verdict.CONSISTENT else f": {result.worst.describe()}"
    lines += [
        f"Verdict: {verdict.upper()}{worst}",
        f"What to do: {result.advice}",
        history,
    ]
    return "\n".join(lines)


def _chi2_line(c: Chi2) -> str:
    state = "within" if c.consistent else "BEYOND"
    return f"{c.kind} {c.value:.2f} over {c.dof}, {state} its limit {c.limit:.2f}"
