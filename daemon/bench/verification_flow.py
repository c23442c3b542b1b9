"""The verification run behind ``idcmmd verify``, after ISO 10360-12 / ASME B89.4.22.

The length test (the cuboid's certified length at locations spread over
heights, orientations and out to near the reach limit) and the single-point
articulation test (the stylus tip in a conical seat, the arm swung through
several articulations at several places), evaluated with the nominal and
with the calibrated model from the same readings, side by side, with a
pass/fail against the maximum permissible errors given; an emulated run adds
the true arm's figures on the same readings (what a perfect calibration gives).

The collection is the bench workflow (:class:`~idcmm.daemon.bench.workflow.Workflow`)
that ``idcmmd calibrate`` extends too: every still pedal press is checked and
recorded before the next prompt, so ``--resume FILE`` continues a killed run
exactly where it stopped; ``--resume`` without an arm evaluates a complete
session again. The calibration verified is the one given (``--calibration``),
else the one installed (the daemon's settings; for ``--emulate`` where
``idcmmd calibrate --emulate --install`` puts it); an emulated arm with none
installed gets a demonstration calibration solved from a simulated session,
and the report says so.

:meth:`VerificationFlow.run` returns the command's exit status: 0 done (and
passed, when MPEs are given), 1 a test failed its MPE or, guarded, was indeterminate.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from idcmm.calibration.decision import DEFAULT_DECISION_RULE, Conformance, DecisionRule
from idcmm.calibration.fileio import FileFormatError
from idcmm.calibration.files import (
    calibration_document,
    parse_calibration,
    read_calibration,
    write_calibration,
)
from idcmm.calibration.fixture import PAPER_BOUNDS_MM, PAPER_HOLE_DISTANCE_MM
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.planning.verification import (
    VerificationPlan,
    describe_length_location,
    plan_verification,
)
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import Session, SessionWriter, read_session
from idcmm.calibration.uncertainty import NO_COVARIANCE
from idcmm.calibration.verify import Verification, verify_session
from idcmm.calibration.verify_report import format_report
from idcmm.daemon.bench.arms import EMULATED_TRUE, ArmSource
from idcmm.daemon.bench.display import Display
from idcmm.daemon.bench.engine import Outcome, OutcomeKind
from idcmm.daemon.bench.errors import GuideError
from idcmm.daemon.bench.install import daemon_calibration, emulated_install_path
from idcmm.daemon.bench.options import Remembered, VerifyOptions
from idcmm.daemon.bench.steps import SpatStep, Step, StepKind, next_step, spat_steps
from idcmm.daemon.bench.workflow import Workflow, command_line
from idcmm.daemon.calspec import SpecKind, file_of, parse_spec
from idcmm.daemon.outputs import check_plot

log = logging.getLogger(__name__)

TOOL = "idcmmd verify"
TESTS = {"length": ("length",), "spat": ("spat",), "all": ("length", "spat")}
#: The demonstration calibration's source, as the report names it.
DEMONSTRATION = "a demonstration calibration solved from a simulated paper session"

__all__ = ["VerificationFlow", "make_steps", "simulated_calibration"]


def _check_counts(opts: VerifyOptions) -> None:
    for flag, value, least in (
        ("--locations", opts.locations, 1),
        ("--places", opts.places, 1),
        ("--articulations", opts.articulations, 2),
    ):
        if value < least:
            raise GuideError(f"{flag}: at least {least}, got {value}")


# ------------------------------------------------------------------ steps, records
def make_steps(plan: VerificationPlan, tests: Sequence[str]) -> list[Step]:
    """Length locations (hole 0, hole 1) first, then every articulation of every place."""
    steps: list[Step] = []
    if "length" in tests:
        for j, placement in enumerate(plan.length):
            for hole in (0, 1):
                steps.append(Step(len(steps), StepKind.INSERTION, j, hole, placement))
    if "spat" in tests:
        steps.extend(spat_steps(plan.spat, start=len(steps), validation=True))
    return steps


class VerificationFlow(Workflow):
    """``idcmmd verify``'s run: length pairs and articulations, then the report."""

    tool = TOOL
    noun = "readings"
    folder_prefix = "idcmm-verify-"
    file_prefix = "verify-"

    def __init__(
        self, opts: VerifyOptions, source: ArmSource | None, display: Display, out: TextIO
    ) -> None:
        self.opts = opts
        super().__init__(opts.bench, source, display)
        self.out = out
        self.plan: VerificationPlan | None = None
        self.tests: tuple[str, ...] = TESTS[opts.test]
        self.calibrated: tuple[KinematicModel, str] | None = None

    def given(self) -> Remembered:
        o = self.opts
        return Remembered(
            calibration=o.calibration,
            config=o.config,
            mpe_length=o.mpe_length,
            mpe_spat=o.mpe_spat,
            plot=o.plot,
            decision_rule=o.decision_rule,
        )

    # ----------------------------------------------------------------- checks
    def check_args(self) -> None:
        _check_counts(self.opts)
        super().check_args()
        if self.opts.plot:
            check_plot("--plot", self.opts.plot)

    @property
    def plan_seed(self) -> int:
        """The seed of the plan (and of a demonstration calibration): ``--seed``'s."""
        return self.seed

    @property
    def rule(self) -> DecisionRule:
        """The decision rule of the verdicts (``--decision-rule``, else the default)."""
        return DecisionRule(self.remembered.decision_rule or DEFAULT_DECISION_RULE)

    def prepare(self) -> None:
        if self.remembered.plot and self.remembered.plot != self.opts.plot:
            check_plot("--plot", self.remembered.plot)
        own = self.source.own_calibration if self.source is not None else None
        self.calibrated = self.choose_calibration(own=own, emulated=self.true_model is not None)
        self.check_decidable()

    def check_model(self) -> KinematicModel:
        """The calibration under verification: the model the readings are checked against."""
        return self.calibrated[0] if self.calibrated is not None else super().check_model()

    def check_decidable(self) -> None:
        """Refuse MPEs under the guarded rule for a calibration that states no uncertainty."""
        assert self.calibrated is not None
        model, source = self.calibrated
        r = self.remembered
        mpes = r.mpe_length is not None or r.mpe_spat is not None
        if mpes and self.rule is DecisionRule.GUARDED and model.covariance is None:
            raise GuideError(
                f"{source}: {NO_COVARIANCE}, so the guarded decision rule cannot pass it; "
                "recalibrate (idcmmd calibrate writes the covariance) or decide by "
                "--decision-rule simple"
            )

    def run(self) -> int:
        if self.source is not None:
            return super().run()
        self.check_args()
        self.resume_options()
        self.session_path, self.workdir = self.paths()
        session, self.nominal, self.tests, self.nominal_source = recorded(self.opts)
        emulated = bool(session.header.meta.get("emulated"))
        own = emulated_install_path() if emulated else None
        self.calibrated = self.choose_calibration(own=own, emulated=emulated)
        self.check_decidable()
        return self.report(session, emulated=emulated)

    def choose_calibration(self, *, own: Path | None, emulated: bool) -> tuple[KinematicModel, str]:
        """The model under verification and where it came from (before anything starts).

        ``own``: where an emulated arm's installed calibration is.
        """
        spec = self.remembered.calibration
        if spec is not None and spec != "simulated":
            return load_model(spec), spec
        if spec is None:
            installed = installed_calibration(self.remembered.config, own=own)
            if installed is not None:
                self.display.line(f"calibration: the installed one, {installed}")
                return read_calibration(installed), str(installed)
            if not emulated:
                raise GuideError(
                    "no calibration to verify: none is installed (the daemon's settings name "
                    "no calibration file); name one with --calibration CAL"
                )
        elif not emulated:
            raise GuideError("--calibration simulated only makes sense for an emulated arm")
        self.display.line(
            f"calibration: none given or installed for the emulated arm; verifying {DEMONSTRATION} "
            "(run idcmmd calibrate --emulate --install to verify your own)"
        )
        model = simulated_calibration(self.plan_seed, self.workdir)
        return model, DEMONSTRATION

    # ---------------------------------------------------------------- session
    def open_session(self, path: Path, identity: dict[str, str]) -> SessionWriter:
        assert self.nominal is not None
        if self.options.resume:
            writer, self.plan, self.tests = resume_session(path)
            self.refuse_other_arm(writer, identity)
            return writer
        meta = {
            "tool": TOOL,
            "tests": list(self.tests),
            "emulated": self.true_model is not None,
            "nominal": calibration_document(self.nominal),
            "nominal_source": self.nominal_source,
            "options": self.remembered.to_json(),
        }
        writer, self.plan = new_session(
            self.opts, path, identity, self.planning_model(), self.tests, seed=self.plan_seed,
            meta=meta, counts_per_rev=self.counts_per_rev,
        )  # fmt: skip
        return writer

    def make_steps(self) -> list[Step]:
        assert self.plan is not None
        return make_steps(self.plan, self.tests)

    def plan_line(self) -> str:
        plan = self.plan
        assert plan is not None
        return (
            f"plan: {len(plan.length)} length locations on heights {list(plan.heights_mm)} mm "
            f"out to near the reach limit, {len(plan.spat)} articulation places × "
            f"{len(plan.spat[0].articulations) if plan.spat else 0} articulations"
        )

    # ---------------------------------------------------------------- prompts
    def prompt(self, step: Step, attempt: int) -> str:
        plan = self.plan
        assert plan is not None
        if isinstance(step, SpatStep):
            return self.spat_prompt(step, attempt, places=len(plan.spat), plate_mm=plan.plate_mm)
        again = " (again)" if attempt else ""
        where = ""
        if step.hole == 0:
            where = f" — place the cuboid {describe_length_location(plan, step.location)}"
        return (
            f"Length test, location {step.location + 1} of {len(plan.length)}{where}\n"
            f"  insert in hole {step.hole}, press the pedal{again}   [other pedal or 'u': undo]"
        )

    def progress(self, outcome: Outcome) -> str | None:
        if outcome.kind not in (OutcomeKind.RECORDED, OutcomeKind.UNDONE):
            return None
        session = self.session
        n_length = sum(1 for s in self.steps if s.kind is StepKind.INSERTION) // 2
        n_spat = sum(1 for s in self.steps if s.kind is StepKind.SPAT)
        return (
            f"length {len(session.complete_locations())}/{n_length} locations · "
            f"articulations {len(session.spat)}/{n_spat}"
        )

    # ----------------------------------------------------------------- finish
    def finish(self) -> int:
        assert self.session_path is not None
        return self.report(read_session(self.session_path), emulated=self.true_model is not None)

    def report(self, session: Session, *, emulated: bool) -> int:
        assert self.nominal is not None and self.calibrated is not None
        models = {"nominal": self.nominal}
        sources = {"nominal": self.nominal_source}
        if emulated:  # what a perfect calibration would give on the same readings
            models["true arm"] = self.true_model or load_preset(EMULATED_TRUE)
            sources["true arm"] = "the emulated arm's true model (paper Table 2)"
        models["calibrated"], sources["calibrated"] = self.calibrated  # last: the one verified
        verification = verify_session(
            session,
            models,
            tests=self.tests,
            mpe_length_mm=self.remembered.mpe_length,
            mpe_spat_mm=self.remembered.mpe_spat,
            sources=sources,
            rule=self.rule,
        )
        if self.options.json:
            doc = verification.to_json()
            bench = self.bench_json()
            if bench is not None:
                doc["bench"] = bench
            self.out.write(json.dumps(doc, indent=2) + "\n")
        else:
            self.out.write(format_report(verification) + "\n")
        self.out.flush()
        plot = self.remembered.plot
        if plot:
            plot_verification(verification, plot)
            self.display.line(f"plot written to {plot}")
        return 0 if verification.decision in (None, Conformance.PASS) else 1

    def finish_command(self) -> str:
        cal = self.calibrated[1] if self.calibrated else "CAL.json"
        spec = self.remembered.calibration or (cal if Path(cal).exists() else None)
        r = self.remembered
        return command_line(
            "idcmmd", "verify", "--resume", self.session_path,
            *(("--calibration", spec) if spec else ()),
            *(("--plot", r.plot) if r.plot else ()),
            *(("--mpe-length", r.mpe_length) if r.mpe_length else ()),
            *(("--mpe-spat", r.mpe_spat) if r.mpe_spat else ()),
            *(("--decision-rule", r.decision_rule) if r.decision_rule else ()),
            "--json" if self.options.json else None,
        )  # fmt: skip


def installed_calibration(config: str | None, *, own: Path | None) -> Path | None:
    """The calibration file the daemon would use (``--config``'s), if there is one.

    ``own`` is an emulated arm's (where ``idcmmd calibrate --emulate --install``
    puts it), used when no ``--config`` is given.
    """
    if own is not None and not config:
        return own if own.is_file() else None
    spec, _ = daemon_calibration(config)
    path = file_of(spec)
    if path is None:  # none, the arm's own, a preset: nothing installed
        return None
    if not path.is_file():
        raise GuideError(f"the installed calibration {path} (the daemon's settings) does not exist")
    return path


def load_model(spec: str) -> KinematicModel:
    """A model from a calibration file or ``preset:NAME``."""
    parsed = parse_spec(spec)
    if parsed.kind is SpecKind.ARM:
        raise GuideError("--calibration: 'arm' (the EEPROM model) is the nominal, not one to use")
    try:
        return parsed.load()
    except FileFormatError as exc:
        if parsed.kind is SpecKind.PRESET:
            raise GuideError(f"--calibration: {exc.problems[0][1]}") from None
        raise


def simulated_calibration(seed: int, workdir: Path) -> KinematicModel:
    """The paper's experiment simulated and solved as ``idcmmd calibrate solve`` does.

    45 training and 15 validation locations on the plate and the 80 mm block,
    the wrist turned over at every other one; written to ``workdir``.
    """
    from idcmm.calibration.simulation.experiment import simulate_preset
    from idcmm.calibration.solver.calibrate import calibrate_session

    folder = workdir / "simulated-calibration"
    paths = simulate_preset(
        folder, seed=seed, heights_mm=(30.0, 80.0), wrist_flip="alternate", overwrite=True
    )
    cal = calibrate_session(
        read_session(paths["train"]),
        read_calibration(paths["nominal"]),
        seed=0,
        validate=read_session(paths["validate"]),
    )
    out = folder / "calibration.json"
    write_calibration(cal.model, out)
    log.info("simulated calibration written to %s", out)
    return cal.model


# --------------------------------------------------------------------- sessions
def _read_plan(meta: dict[str, Any]) -> tuple[VerificationPlan, tuple[str, ...]]:
    if meta.get("tool") != TOOL:
        raise ValueError("no verification plan in its header")
    return VerificationPlan.from_json(meta["plan"]), tuple(str(t) for t in meta["tests"])


def resume_session(path: Path) -> tuple[SessionWriter, VerificationPlan, tuple[str, ...]]:
    """Reopen ``--resume`` with its plan and tests (the caller checks it is this arm's)."""
    writer = SessionWriter.resume(path)
    try:
        plan, tests = _read_plan(writer.session.header.meta)
    except (KeyError, TypeError, ValueError) as exc:
        writer.close()
        raise GuideError(f"{path}: not a session of {TOOL} ({exc})") from None
    return writer, plan, tests


def new_session(
    opts: VerifyOptions,
    path: Path,
    identity: dict[str, str],
    planning_model: KinematicModel,
    tests: Sequence[str],
    *,
    seed: int,
    meta: dict[str, Any],
    counts_per_rev: tuple[int, ...] | None = None,
) -> tuple[SessionWriter, VerificationPlan]:
    """Plan the tests and create the session; ``meta`` goes into its header, with the plan."""
    d = opts.hole_distance or PAPER_HOLE_DISTANCE_MM
    plan = plan_verification(
        planning_model,
        seed=seed,
        locations=opts.locations if "length" in tests else 0,
        places=opts.places if "spat" in tests else 0,
        articulations=opts.articulations,
        hole_distance_mm=d,
    )
    bounds = (
        PAPER_BOUNDS_MM if PAPER_BOUNDS_MM[0] <= d <= PAPER_BOUNDS_MM[1] else (d - 0.25, d + 0.25)
    )
    try:
        writer = SessionWriter.create(
            path,
            hole_distance_mm=d,
            bounds_mm=bounds,
            arm=identity,
            meta={**meta, "plan": plan.to_json()},
            counts_per_rev=counts_per_rev,
        )
    except FileExistsError:
        raise GuideError(f"{path} exists: continue it with --resume {path}") from None
    return writer, plan


def recorded(opts: VerifyOptions) -> tuple[Session, KinematicModel, tuple[str, ...], str]:
    """A complete session evaluated without an arm: (session, nominal, tests, nominal source)."""
    path = opts.bench.resume
    assert path is not None
    session = read_session(path)
    meta = session.header.meta
    try:
        plan, tests = _read_plan(meta)
    except (KeyError, TypeError, ValueError) as exc:
        raise GuideError(f"{path}: not a session of {TOOL} ({exc})") from None
    todo = next_step(make_steps(plan, tests), session)
    if todo is not None:
        raise GuideError(
            f"{path} is not complete ({todo.describe()} is next): "
            "continue it with --port URL or --emulate"
        )
    if opts.bench.nominal:
        return session, read_calibration(opts.bench.nominal), tests, opts.bench.nominal
    if "nominal" not in meta:
        raise GuideError(f"{path}: no nominal model in its header; pass --nominal CAL")
    nominal = parse_calibration(json.dumps(meta["nominal"]), source=f"{path}: header meta.nominal")
    return session, nominal, tests, str(meta.get("nominal_source", "the session header"))


def plot_verification(v: Verification, path: str | Path) -> None:
    """Per-location errors of every model, length test above, SPAT below (matplotlib)."""
    import matplotlib  # checked before the run (outputs.check_plot)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(v.models)
    panels = [t for t in ("length", "spat") if getattr(v, t)]
    fig, axes = plt.subplots(len(panels), 1, figsize=(10, 3.6 * len(panels)), squeeze=False)
    width = 0.8 / len(names)
    for ax, test in zip(axes[:, 0], panels, strict=True):
        if test == "length":
            first = v.length[names[0]]
            x = np.arange(first.n)
            for i, n in enumerate(names):
                ax.bar(x + i * width, v.length[n].errors_mm, width, label=n)
            if first.mpe_mm is not None:
                for s in (1, -1):
                    ax.axhline(s * first.mpe_mm, color="k", ls="--", lw=0.8)
            ax.set_xticks(x + width * (len(names) - 1) / 2, [str(loc) for loc in first.locations])
            ax.set_xlabel("length-test location")
            ax.set_ylabel("E = measured − certified (mm)")
            ax.axhline(0.0, color="k", lw=0.5)
            ax.set_title(f"Length test, certified {first.certified_mm:.3f} mm")
        else:
            first_s = v.spat[names[0]]
            labels = [f"{p.place}.{a}" for p in first_s.places for a in p.articulations]
            x = np.arange(len(labels))
            for i, n in enumerate(names):
                dev = np.concatenate([p.deviations_mm for p in v.spat[n].places])
                ax.bar(x + i * width, dev, width, label=n)
            if first_s.mpe_mm is not None:
                ax.axhline(first_s.mpe_mm, color="k", ls="--", lw=0.8)
            ax.set_xticks(x + width * (len(names) - 1) / 2, labels, rotation=90, fontsize=7)
            ax.set_xlabel("place.articulation")
            ax.set_ylabel("δ from the place's mean (mm)")
            ax.set_yscale("log")
            ax.set_title("Single-point articulation test")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
