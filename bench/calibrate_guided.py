"""Benchmark: the full emulated guided calibration, as a user runs it.

Runs ``idcmmd calibrate --emulate --yes --install`` in a fresh process per
seed (16 repeats + 45 + 15 locations through the real driver over a
pseudo-terminal, solve, report, install into a temporary directory) and
reports the wall time and the held-out mean hole-distance error before and
after, recomputed here from the session file and the installed calibration.
Targets (issue 6): under 60 s, at least 3× better than nominal.

    python bench/calibrate_guided.py [--seeds 0,1] [--locations 45 --validation 15 --repeats 16]

Prints the figures as JSON, then as a table.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from idcmm.calibration.model import KinematicModel, load_preset
from idcmm.calibration.session import read_session


def held_out_mean(model: KinematicModel, q0: np.ndarray, q1: np.ndarray, d: float) -> float:
    p0, _ = model.tip_and_axis(q0)
    p1, _ = model.tip_and_axis(q1)
    return float(np.mean(np.abs(np.linalg.norm(p0 - p1, axis=1) - d)))


def run_once(seed: int, locations: int, validation: int, repeats: int) -> dict[str, object]:
    with tempfile.TemporaryDirectory(prefix="idcmm-bench-") as tmp:
        folder = Path(tmp)
        session, target = folder / "session.jsonl", folder / "daemon" / "calibration.json"
        argv = [
            sys.executable, "-m", "idcmm.daemon", "calibrate", "--emulate", "--yes",
            "--seed", str(seed), "--locations", str(locations), "--validation", str(validation),
            "--repeats", str(repeats), "--session", str(session),
            "--install", "--install-to", str(target),
        ]  # fmt: skip
        t0 = time.perf_counter()
        proc = subprocess.run(argv, capture_output=True, text=True, check=False)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise SystemExit(
                f"seed {seed}: exit {proc.returncode}\n{proc.stdout[-2000:]}{proc.stderr}"
            )
        collected = re.search(r"collected (\d+) insertions in ([\d.]+) s", proc.stdout)
        s = read_session(session)
        q0, q1, _ = s.pairs(validation=True)
        d = s.hole_distance_mm
        before = held_out_mean(load_preset("paper-nominal"), q0, q1, d)
        after = held_out_mean(KinematicModel.load(target), q0, q1, d)
        floor = held_out_mean(load_preset("paper-true"), q0, q1, d)
        return {
            "seed": seed,
            "wall_s": wall,
            "insertions": int(collected.group(1)) if collected else None,
            "collection_s": float(collected.group(2)) if collected else None,
            "held_out_before_mm": before,
            "held_out_after_mm": after,
            "true_model_mm": floor,
            "improvement": before / after,
        }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0", help="comma-separated seeds (0)")
    ap.add_argument("--locations", type=int, default=45)
    ap.add_argument("--validation", type=int, default=15)
    ap.add_argument("--repeats", type=int, default=16)
    a = ap.parse_args()
    rows = [run_once(int(s), a.locations, a.validation, a.repeats) for s in a.seeds.split(",") if s]
    doc = {"benchmark": "calibrate_guided", "targets": {"wall_s": 60, "improvement": 3}}
    print(json.dumps({**doc, "runs": rows}, indent=2))
    print()
    print(
        f"{'seed':>4} {'wall s':>7} {'collect s':>9} {'insertions':>10} {'before mm':>10} "
        f"{'after mm':>9} {'true mm':>8} {'×':>5}"
    )
    for r in rows:
        print(
            f"{r['seed']:>4} {r['wall_s']:>7.1f} {r['collection_s']:>9.1f} {r['insertions']:>10} "
            f"{r['held_out_before_mm']:>10.4f} {r['held_out_after_mm']:>9.4f} "
            f"{r['true_model_mm']:>8.4f} {r['improvement']:>5.1f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
