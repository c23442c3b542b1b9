"""The interim check on the emulator: a fresh calibration consistent, a drifted joint 2 flagged.

1. A fresh calibration: ``idcmmd calibrate --emulate --yes --install-to`` in a
   temporary folder (or ``--calibration FILE``).
2. Three emulated ``idcmmd check`` runs over a real pty, against it: the
   reference (seed 1), a second check (seed 2), and one with the emulated
   arm's joint 2 reading 0.02° more (``--emulate-offset-deg 0,0.02,0,0,0``,
   seed 4): verdict, exit status, the figure furthest out, the wall time.
3. The check's bench time by the time model (20 s a cuboid placement, 6 s an
   insertion, 20 s a seat placement, 5 s an articulation).
4. ``--simulated N`` pairs of checks with the emulated operator's seating and
   the emulated encoders' counts, without the pty (the same readings, fast):
   how often a consistent arm is called drifted (the design says 1 % per
   comparison), how often the 0.02° drift is found, and joint 2's estimated
   shift against its stated uncertainty.

Prints JSON, then a table.

    python bench/check.py [--calibration FILE] [--simulated 100] [--json-out FILE]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from _common import figure_table

from idcmm.calibration.check import (
    CheckReadings,
    bench_time_s,
    evaluate_check,
    plan_check,
    plan_digest,
)
from idcmm.calibration.check_history import Verdict, read_history
from idcmm.calibration.figure_uncertainty import Readings
from idcmm.calibration.files import read_calibration
from idcmm.calibration.ik import joint_corrections, reading_from_gamma_one
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.presets import load_preset
from idcmm.calibration.simulation.demo_arm import DemoArm
from idcmm.daemon.bench.arms import EMULATED_COUNTS_PER_REV, EMULATED_TRUE
from idcmm.daemon.bench.operators import EmulatedOperator
from idcmm.daemon.bench.verification_flow import make_steps
from idcmm.daemon.cli import main

DRIFT_DEG = np.array([0.0, 0.02, 0.0, 0.0, 0.0])
DRIFT_FLAG = ",".join(f"{v:g}" for v in DRIFT_DEG)


def quiet(argv: list[str]) -> tuple[int, str, float]:
    """``idcmmd ARGV`` in this process: exit status, stdout, wall seconds."""
    out, err = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), time.perf_counter() - t0


def fresh_calibration(folder: Path) -> tuple[Path, float]:
    target = folder / "state" / "calibration.json"
    argv = ["calibrate", "--emulate", "--yes", "--install", "--install-to", str(target)]
    argv += ["--session", str(folder / "calibrate.jsonl")]
    rc, out, wall = quiet(argv)
    if rc != 0 or not target.is_file():
        raise SystemExit(f"the emulated calibration failed ({rc}):\n{out}")
    return target, wall


def emulated_checks(cal: Path, folder: Path) -> list[dict[str, Any]]:
    runs = []
    for name, seed, extra in (
        ("reference", 1, []),
        ("second check", 2, []),
        ("joint 2 +0.02°", 4, ["--emulate-offset-deg", DRIFT_FLAG]),
    ):
        argv = ["check", "--emulate", "--yes", "--calibration", str(cal), "--seed", str(seed)]
        argv += ["--session", str(folder / f"check-{seed}.jsonl"), *extra]
        rc, _, wall = quiet(argv)
        record = read_history(cal.with_name("checks.jsonl"))[-1]
        joint2 = None
        if record.get("positions"):
            joint2 = record["positions"]["zero_shifts"][1]
        runs.append(
            {
                "check": name,
                "exit": rc,
                "verdict": record["verdict"],
                "worst": record["worst"],
                "figures_chi2": record["figures"],
                "joint2_shift": joint2,
                "wall_s": round(wall, 2),
            }
        )
    return runs


class Simulated:
    """Check readings as the emulated arm gives them, without the pty."""

    def __init__(self, true: KinematicModel) -> None:
        self.true = true
        self.plan = plan_check(true)
        self.steps = make_steps(self.plan, ("length", "spat"))
        self.e, self.f = joint_corrections(true)
        self.count_deg = 360.0 / np.array(EMULATED_COUNTS_PER_REV)

    def readings(self, seed: int, offset_deg: np.ndarray) -> CheckReadings:
        op = EmulatedOperator(None, self.true, seed=seed, home_gamma_deg=DemoArm.CENTER_DEG)  # type: ignore[arg-type]
        rows = []
        for step in self.steps:
            theta = np.array(reading_from_gamma_one(self.e, self.f, op.target(step))) + offset_deg
            rows.append(np.round(theta / self.count_deg) * self.count_deg)
        q = np.array(rows)
        m = len(self.plan.length)
        return CheckReadings(
            Readings(q[0 : 2 * m : 2]),
            Readings(q[1 : 2 * m : 2]),
            Readings(q[2 * m :]),
            self.plan.hole_distance_mm,
        )


def simulated_rates(cal: KinematicModel, n: int) -> dict[str, Any]:
    sim = Simulated(load_preset(EMULATED_TRUE))
    digest, now = plan_digest(sim.plan), datetime.now(UTC)
    zero = np.zeros(5)
    first_flagged = second_flagged = drift_found = 0
    still, drifted, stated = [], [], []
    for k in range(n):
        ref = evaluate_check(
            sim.readings(1000 + k, zero), cal, plan=digest, reference=None, now=now
        )
        a = evaluate_check(
            sim.readings(2000 + k, zero), cal, plan=digest, reference=ref.reference, now=now
        )
        b = evaluate_check(
            sim.readings(3000 + k, DRIFT_DEG), cal, plan=digest, reference=ref.reference, now=now
        )
        first_flagged += ref.verdict is Verdict.DRIFTED
        second_flagged += a.verdict is Verdict.DRIFTED
        drift_found += b.verdict is Verdict.DRIFTED
        assert a.positions is not None and b.positions is not None
        still.append(a.positions.zero_shifts[1].value)
        drifted.append(b.positions.zero_shifts[1].value)
        stated.append(a.positions.zero_shifts[1].expanded / 2)
    return {
        "pairs": n,
        "reference_flagged": first_flagged / n,
        "consistent_flagged": second_flagged / n,
        "drift_found": drift_found / n,
        "joint2_no_drift_mean_deg": float(np.mean(still)),
        "joint2_no_drift_sd_deg": float(np.std(still, ddof=1)),
        "joint2_stated_u_deg": float(np.mean(stated)),
        "joint2_drifted_mean_deg": float(np.mean(drifted)),
        "joint2_drifted_sd_deg": float(np.std(drifted, ddof=1)),
    }


def table(doc: dict[str, Any]) -> str:
    rows: list[tuple[str, str, str]] = []
    if doc.get("calibrate_wall_s") is not None:
        rows.append(("emulated calibration (fresh)", f"{doc['calibrate_wall_s']:.0f} s wall", ""))
    targets = {"reference": "consistent", "second check": "consistent"}
    for run in doc["emulated"]:
        shift = run["joint2_shift"]
        j2 = (
            ""
            if shift is None
            else f", joint 2 {shift['value_deg']:+.4f}° (U {shift['U_deg']:.4f}°)"
        )
        rows.append(
            (
                f"check: {run['check']}",
                f"{run['verdict']} (exit {run['exit']}{j2})",
                targets.get(run["check"], "drifted"),
            )
        )
        rows.append((f"  wall time, emulated: {run['check']}", f"{run['wall_s']:.1f} s", ""))
    rows.append(("check at the bench (time model)", f"{doc['bench_time_s']:.0f} s", "≤ 150 s"))
    s = doc.get("simulated")
    if s:
        n = s["pairs"]
        rows += [
            (
                f"consistent arm called drifted ({n} checks)",
                f"{100 * s['consistent_flagged']:.1f} %",
                "≤ 2 % (1 % a comparison)",
            ),
            (f"first check called drifted ({n})", f"{100 * s['reference_flagged']:.1f} %", "≤ 1 %"),
            (f"joint 2 +0.02° found ({n})", f"{100 * s['drift_found']:.1f} %", "high"),
            (
                "joint 2 shift, no drift: sd / stated u",
                f"{s['joint2_no_drift_sd_deg']:.4f}° / {s['joint2_stated_u_deg']:.4f}°",
                "sd ≈ u",
            ),
            (
                "joint 2 shift, +0.02°: mean ± sd",
                f"{s['joint2_drifted_mean_deg']:+.4f}° ± {s['joint2_drifted_sd_deg']:.4f}°",
                "≈ +0.02°",
            ),
        ]  # fmt: skip
    return figure_table(rows)


def main_bench() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--calibration", metavar="FILE", help="check this calibration (else calibrate)")
    ap.add_argument("--simulated", type=int, default=100, metavar="N", help="simulated pairs (100)")
    ap.add_argument("--json-out", metavar="FILE", help="also write the JSON here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="idcmm-bench-check-") as tmp:
        folder = Path(tmp)
        wall = None
        if args.calibration:
            cal = folder / "state" / "calibration.json"
            cal.parent.mkdir(parents=True)
            cal.write_bytes(Path(args.calibration).read_bytes())
        else:
            cal, wall = fresh_calibration(folder)
        model = read_calibration(cal)
        doc: dict[str, Any] = {
            "calibration": args.calibration or "fresh: idcmmd calibrate --emulate --yes",
            "calibration_digest": model.digest(),
            "calibrate_wall_s": wall,
            "emulated": emulated_checks(cal, folder),
            "bench_time_s": bench_time_s(plan_check(model)),
            "simulated": simulated_rates(model, args.simulated) if args.simulated else None,
        }
    text = json.dumps(doc, indent=2)
    print(text)
    if args.json_out:
        Path(args.json_out).write_text(text + "\n", encoding="utf-8")
    print()
    print(table(doc))


if __name__ == "__main__":
    main_bench()
