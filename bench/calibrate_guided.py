"""Benchmark: the full emulated guided calibration, then its verification, as a user runs them.

Per seed, in fresh processes with a private state folder: ``idcmmd calibrate
--emulate --yes --install`` (16 repeats + 45 + 15 locations and the cone seat,
4 places × 8 articulations, through the real driver over a pseudo-terminal;
solve, report, install where ``verify --emulate`` looks), then ``idcmmd
verify --emulate --json`` of the installed calibration. Reports the wall
times, the held-out mean hole-distance error before and after (recomputed
here from the session and the installed file) and the verification's SPAT 2σ
and length max |E| of the calibrated model as ratios to the emulated arm's
true model on the same readings. ``--compare-holes-only`` adds, in the same
run, the holes-only calibration (``--no-articulation``) as the baseline.
Targets (issue 11): guided flow ≤ 90 s; SPAT 2σ ≤ 1.3× and length max |E| ≤
1.2× the true arm's.

    python bench/calibrate_guided.py [--seeds 0,1] [--compare-holes-only]

Prints the figures as JSON, then as a table.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from idcmm.calibration.files import read_calibration
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import read_session


def held_out_mean(model: KinematicModel, q0: np.ndarray, q1: np.ndarray, d: float) -> float:
    p0, _ = model.tip_and_axis(q0)
    p1, _ = model.tip_and_axis(q1)
    return float(np.mean(np.abs(np.linalg.norm(p0 - p1, axis=1) - d)))


def run_once(
    seed: int, locations: int, validation: int, repeats: int, *, holes_only: bool = False
) -> dict[str, object]:
    with tempfile.TemporaryDirectory(prefix="idcmm-bench-") as tmp:
        folder = Path(tmp)
        env = {**os.environ, "XDG_STATE_HOME": str(folder / "state")}
        session = folder / "session.jsonl"
        argv = [
            sys.executable, "-m", "idcmm.daemon", "calibrate", "--emulate", "--yes",
            "--seed", str(seed), "--locations", str(locations), "--validation", str(validation),
            "--repeats", str(repeats), "--session", str(session), "--install",
            *(["--no-articulation"] if holes_only else []),
        ]  # fmt: skip
        t0 = time.perf_counter()
        proc = subprocess.run(argv, capture_output=True, text=True, check=False, env=env)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise SystemExit(
                f"seed {seed}: exit {proc.returncode}\n{proc.stdout[-2000:]}{proc.stderr}"
            )
        collected = re.search(r"collected (\d+) insertions in ([\d.]+) s", proc.stdout)
        target = Path(env["XDG_STATE_HOME"]) / "idcmm" / "emulated" / "calibration.json"
        s = read_session(session)
        q0, q1, _ = s.pairs(validation=True)
        d = s.hole_distance_mm
        before = held_out_mean(load_preset("paper-nominal"), q0, q1, d)
        after = held_out_mean(read_calibration(target), q0, q1, d)
        floor = held_out_mean(load_preset("paper-true"), q0, q1, d)
        verify = [
            sys.executable, "-m", "idcmm.daemon", "verify", "--emulate", "--yes",
            "--seed", str(seed + 100), "--session", str(folder / "verify.jsonl"), "--json",
        ]  # fmt: skip
        t1 = time.perf_counter()
        vproc = subprocess.run(verify, capture_output=True, text=True, check=False, env=env)
        verify_wall = time.perf_counter() - t1
        if vproc.returncode != 0 or "the installed one" not in vproc.stderr:
            raise SystemExit(f"verify seed {seed}: exit {vproc.returncode}\n{vproc.stderr[-2000:]}")
        doc = json.loads(vproc.stdout)
        spat = {m: doc["spat"][m]["two_sigma_mm"] for m in ("nominal", "calibrated", "true arm")}
        length = {m: doc["length"][m]["max_abs_mm"] for m in ("nominal", "calibrated", "true arm")}
        return {
            "seed": seed,
            "design": "holes only" if holes_only else "holes + cone seat",
            "wall_s": wall,
            "insertions": int(collected.group(1)) if collected else None,
            "collection_s": float(collected.group(2)) if collected else None,
            "held_out_before_mm": before,
            "held_out_after_mm": after,
            "true_model_mm": floor,
            "improvement": before / after,
            "verify_wall_s": verify_wall,
            "spat_two_sigma_mm": spat,
            "length_max_abs_mm": length,
            "spat_ratio_to_true": spat["calibrated"] / spat["true arm"],
            "length_ratio_to_true": length["calibrated"] / length["true arm"],
        }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0", help="comma-separated seeds (0)")
    ap.add_argument("--locations", type=int, default=45)
    ap.add_argument("--validation", type=int, default=15)
    ap.add_argument("--repeats", type=int, default=16)
    ap.add_argument(
        "--compare-holes-only", action="store_true", help="also the --no-articulation design"
    )
    a = ap.parse_args()
    rows = []
    for seed in (int(s) for s in a.seeds.split(",") if s):
        rows.append(run_once(seed, a.locations, a.validation, a.repeats))
        if a.compare_holes_only:
            rows.append(run_once(seed, a.locations, a.validation, a.repeats, holes_only=True))
    targets = {"wall_s": 90, "spat_ratio_to_true": 1.3, "length_ratio_to_true": 1.2}
    doc = {"benchmark": "calibrate_guided", "targets": targets, "runs": rows}
    print(json.dumps(doc, indent=2))
    print()
    print(
        f"{'seed':>4} {'design':>18} {'wall s':>7} {'presses':>7} {'held-out mm':>16} "
        f"{'SPAT 2σ mm cal/true':>20} {'×':>5} {'len max|E| cal/true':>20} {'×':>5} {'verify s':>8}"
    )
    for r in rows:
        sp, ln = r["spat_two_sigma_mm"], r["length_max_abs_mm"]
        print(
            f"{r['seed']:>4} {r['design']:>18} {r['wall_s']:>7.1f} {r['insertions']:>7} "
            f"{r['held_out_before_mm']:>7.4f}→{r['held_out_after_mm']:.4f} "
            f"{sp['calibrated']:>10.4f}/{sp['true arm']:.4f} {r['spat_ratio_to_true']:>5.2f} "
            f"{ln['calibrated']:>10.4f}/{ln['true arm']:.4f} {r['length_ratio_to_true']:>5.2f} "
            f"{r['verify_wall_s']:>8.1f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
