"""The guided pivot behind ``idcmmd probe pivot``: a new stylus's tip from one seat.

The bench workflow (:class:`~idcmm.daemon.bench.workflow.Workflow`) with one
conical seat: the technician puts the new stylus's tip in it and swings the
arm through ``--readings`` articulations (tilted in several directions, both
wrist postures), each a still pedal press checked and saved before the next
prompt. Then, with the kinematics of ``--calibration`` (only its tip is
estimated), the wrist pose of every reading gives ``R_i h + p_i = c``: least
squares for the tip ``h`` and the seat ``c``
(:func:`idcmm.calibration.geometry.pivot`), refused when the swing is too
narrow or the residuals too large. The result is the calibration with only
``tip_mm`` changed and a provenance that says so; ``--install`` puts it where
the daemon reads it (atomic, old file kept as ``.bak``).

``--emulate`` runs against an emulated arm whose stylus is the paper arm's
true one, so the pivot's answer can be checked against it.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from idcmm.calibration.files import calibration_document, write_calibration
from idcmm.calibration.fixture import SpatPlace
from idcmm.calibration.geometry import GeometryError, pivot
from idcmm.calibration.planning.articulations import plan_articulations
from idcmm.calibration.session import SessionWriter, read_session
from idcmm.daemon.bench.arms import EMULATED_TRUE, ArmSource
from idcmm.daemon.bench.display import Display
from idcmm.daemon.bench.engine import Outcome, OutcomeKind
from idcmm.daemon.bench.errors import GuideError
from idcmm.daemon.bench.install import (
    check_installable,
    emulated_install_path,
    install_target,
    put_in_place,
)
from idcmm.daemon.bench.options import InstallOptions, PivotOptions, Remembered
from idcmm.daemon.bench.running import TIP_PARAMETERS
from idcmm.daemon.bench.steps import SpatStep, Step, spat_steps
from idcmm.daemon.bench.verification_flow import installed_calibration, load_model
from idcmm.daemon.bench.workflow import Workflow, command_line
from idcmm.daemon.outputs import check_output, keep_backup
from idcmm.driver.arm import ArmInfo

TOOL = "idcmmd probe pivot"
#: Where the seat goes: in front of the arm, on the plate (mm, base frame).
SEAT_MM = (300.0, 120.0, 30.0)
#: The stylus tilts up to this from vertical: the wider, the better hz is seen.
PIVOT_TILT_DEG = 40.0


class PivotFlow(Workflow):
    """``idcmmd probe pivot``: articulations about one seat, then the tip by least squares."""

    tool = TOOL
    noun = "readings"
    folder_prefix = "idcmm-pivot-"
    file_prefix = "pivot-"
    check_free = TIP_PARAMETERS

    def __init__(self, opts: PivotOptions, source: ArmSource | None, display: Display) -> None:
        self.opts = opts
        super().__init__(opts.bench, source, display)
        self.place: SpatPlace | None = None
        self.result: dict[str, Any] | None = None
        #: The calibration whose kinematics are used, as named (file or preset:NAME).
        self.calibration_spec: str | None = None

    def given(self) -> Remembered:
        i = self.opts.install
        return Remembered(
            out=self.opts.out or None,
            install=i.install,
            install_to=i.install_to,
            config=i.config,
            calibration=self.opts.calibration,
        )

    @property
    def out(self) -> str:
        return self.remembered.out or self.opts.out

    def install_path(self) -> Path:
        r = self.remembered
        own = self.source.own_calibration if self.source is not None else None
        opts = InstallOptions(r.install, r.install_to, r.config, self.opts.install.reload_pid)
        return install_target(opts, own=own)

    def check_args(self) -> None:
        if self.opts.readings < 20:
            raise GuideError("--readings: a pivot needs at least 20 readings")
        if not (math.isfinite(self.opts.max_residual) and self.opts.max_residual > 0):
            raise GuideError("--max-residual must be a positive distance in mm")
        super().check_args()

    def check_outputs(self) -> None:
        if not self.out:
            raise GuideError("--out: name the calibration to write, e.g. --out new-stylus.json")
        check_output("--out", self.out, overwrite=True)
        if self.remembered.install:
            check_installable(self.install_path())

    def run(self) -> int:
        """Collect and solve; ``--resume`` without an arm solves the complete session again."""
        if self.source is not None:
            return super().run()
        self.check_args()
        self.resume_options()
        self.check_outputs()
        self.session_path, self.workdir = self.paths()
        self.load_nominal(None)
        session = read_session(self.session_path)
        meta = session.header.meta
        if meta.get("tool") != TOOL:
            raise GuideError(f"{self.session_path}: not a session of {TOOL}")
        planned = len(meta["plan"]["place"]["articulations"])
        if len(session.spat) < planned:
            raise GuideError(
                f"{self.session_path} holds {len(session.spat)} of {planned} readings: continue "
                f"it with --port URL (or --emulate) --resume {self.session_path}"
            )
        self.collected = True
        return self.finish()

    # ---------------------------------------------------------------- session
    def open_session(self, path: Path, identity: dict[str, str]) -> SessionWriter:
        assert self.nominal is not None
        if self.options.resume:
            writer = SessionWriter.resume(path)
            try:
                meta = writer.session.header.meta
                if meta.get("tool") != TOOL:
                    raise ValueError("no pivot plan in its header")
                self.place = SpatPlace.from_json(meta["plan"]["place"])
            except (KeyError, TypeError, ValueError) as exc:
                writer.close()
                raise GuideError(f"{path}: not a session of {TOOL} ({exc})") from None
            self.refuse_other_arm(writer, identity)
            return writer
        rng = np.random.default_rng(self.seed)
        model = self.planning_model()
        try:
            arts = plan_articulations(
                SEAT_MM, self.opts.readings, rng, model, max_tilt_deg=PIVOT_TILT_DEG
            )
        except ValueError as exc:
            raise GuideError(str(exc)) from None
        self.place = SpatPlace(SEAT_MM, arts)
        d = self.nominal.hole_distance_mm
        meta = {
            "tool": TOOL,
            "emulated": self.true_model is not None,
            "calibration": calibration_document(self.nominal),
            "calibration_source": self.nominal_source,
            "plan": {"seed": self.seed, "place": self.place.to_json()},
            "options": self.remembered.to_json(),
        }
        try:
            return SessionWriter.create(
                path,
                hole_distance_mm=d,
                bounds_mm=(d - 0.25, d + 0.25),
                arm=identity,
                meta=meta,
                counts_per_rev=self.counts_per_rev,
            )
        except FileExistsError:
            raise GuideError(f"{path} exists: continue it with --resume {path}") from None

    def load_nominal(self, info: ArmInfo | None) -> None:
        """The calibration whose kinematics are used (only its tip is estimated)."""
        spec = self.remembered.calibration
        if spec is None:
            emulated = self.true_model is not None
            if self.source is None and self.session_path is not None:  # solving again
                emulated = bool(read_session(self.session_path).header.meta.get("emulated"))
            own = emulated_install_path() if emulated else None
            installed = installed_calibration(self.opts.install.config, own=own)
            if installed is not None:
                spec = str(installed)
            elif emulated:
                spec = f"preset:{EMULATED_TRUE}"  # the emulated arm's own kinematics
            else:
                raise GuideError(
                    "no calibration: none is installed (the daemon's settings name no "
                    "calibration file); name the arm's with --calibration CAL"
                )
        self.calibration_spec = spec
        self.nominal = load_model(spec)
        self.nominal_source = spec

    def nominal_label(self) -> str:
        return self.nominal_source

    def make_steps(self) -> list[Step]:
        assert self.place is not None
        return list(spat_steps([self.place], start=0))

    def plan_line(self) -> str:
        return (
            f"plan: {len(self.steps)} articulations about one seat, tilted up to "
            f"{PIVOT_TILT_DEG:.0f}°"
        )

    def prompt(self, step: Step, attempt: int) -> str:
        assert isinstance(step, SpatStep)
        return self.spat_prompt(step, attempt, places=1, plate_mm=SEAT_MM[2])

    def progress(self, outcome: Outcome) -> str | None:
        if outcome.kind not in (OutcomeKind.RECORDED, OutcomeKind.UNDONE):
            return None
        return f"pivot {len(self.session.spat)}/{len(self.steps)} readings"

    # ----------------------------------------------------------------- finish
    def finish(self) -> int:
        assert self.session_path is not None and self.nominal is not None
        session = read_session(self.session_path)
        readings = np.concatenate([q for _, q in session.spat_readings().values()])
        rotation, origin = self.nominal.stylus_frames(readings)
        try:
            fit = pivot(rotation, origin, min_spread_deg=self.opts.min_spread)
        except GeometryError as exc:
            raise GuideError(f"{exc} (session {self.session_path})") from None
        old = np.array(self.nominal.tip_mm)
        self.result = {
            "readings": len(readings),
            "tip_mm": fit.tip_mm.tolist(),
            "tip_uncertainty_mm": fit.tip_uncertainty_mm.tolist(),
            "previous_tip_mm": old.tolist(),
            "change_mm": float(np.linalg.norm(fit.tip_mm - old)),
            "seat_mm": fit.seat_mm.tolist(),
            "rms_mm": fit.rms_mm,
            "max_mm": fit.max_mm,
            "spread_deg": fit.spread_deg,
        }
        self.display.line(format_pivot(self.result))
        if fit.max_mm > self.opts.max_residual:
            raise GuideError(
                f"the largest residual is {fit.max_mm:.3f} mm (over --max-residual "
                f"{self.opts.max_residual:g}): did the seat or the stylus move? Not written"
            )
        tip = (float(fit.tip_mm[0]), float(fit.tip_mm[1]), float(fit.tip_mm[2]))
        provenance = {
            "method": "probe pivot: only tip_mm changed",
            "from_calibration": self.nominal.digest(),
            "from_source": self.nominal_source,
            "session": str(self.session_path),
            **{k: v for k, v in self.result.items() if k != "previous_tip_mm"},
        }
        model = self.nominal.replace(tip_mm=tip, provenance=provenance)
        keep_backup(self.out)
        write_calibration(model, self.out)
        self.display.line(f"calibration with the new tip written to {self.out}")
        if self.remembered.install:
            why = f"new tip, {self.result['change_mm']:.3f} mm from the old"
            put_in_place(
                model,
                self.install_path(),
                self.display,
                reload_pid=self.opts.install.reload_pid,
                why=why,
            )
        return 0

    def finish_command(self) -> str:
        r = self.remembered
        return command_line(
            "idcmmd", "probe", "pivot", "--resume", self.session_path,
            "--calibration", self.calibration_spec, "--out", self.out,
            "--install" if r.install else None,
            *(("--install-to", r.install_to) if r.install_to else ()),
            *(("--config", r.config) if r.config else ()),
        )  # fmt: skip


def format_pivot(r: dict[str, Any]) -> str:
    def v3(v: list[float]) -> str:
        return "(" + ", ".join(f"{x:.4f}" for x in v) + ")"

    return "\n".join(
        [
            f"pivot of {r['readings']} readings, tilt spread {r['spread_deg']:.1f}°",
            f"  tip_mm (stylus frame) {v3(r['tip_mm'])}  ± {v3(r['tip_uncertainty_mm'])}",
            f"  previous tip_mm       {v3(r['previous_tip_mm'])}  (moved {r['change_mm']:.4f} mm)",
            f"  seat (base frame)     {v3(r['seat_mm'])}",
            f"  residuals             rms {r['rms_mm']:.4f} mm, max {r['max_mm']:.4f} mm",
        ]
    )
