"""Benchmark: the default guided calibration, emulated, with and without an operator's mistakes.

Per seed, in fresh processes with a private state folder:

* a judging pool: ``idcmmd verify --emulate`` collects length-test pairs and
  cone-seat articulations (by default 30 locations, 8 places × 6) through the
  emulated arm's own encoders, the same way for every calibration of that seed
  (the readings do not depend on the calibration verified);
* ``idcmmd calibrate --emulate --yes --json`` with the default design (plus
  ``--repeats R`` and ``--emulate-mistakes N`` as asked), which writes its
  calibration and reports its bench time (by the time model of
  docs/calibration.md), its refusals and each planted mistake (caught or not).

The figures: bench time (estimate and actual, minutes), cuboid placements,
the held-out hole ratio (mean |distance − D| of the pool's pairs, calibrated
over the true arm's) and the articulation spread ratio (RMS of the pool's tips
about their place's mean, calibrated over true), and whether every planted
mistake was caught. Targets (issue 18): ≤ 20 min and ≤ 25 placements, holes
≤ 1.08×, articulation ≤ 1.3×, every mistake caught.

    python bench/guided.py [--seeds 0,1,2,3,4] [--mistakes 0,3] [--repeats default,4,16]
                           [--jobs 2] [-- extra calibrate flags]

Prints the figures as JSON, then as a table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from idcmm.calibration.files import read_calibration
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import Session, read_session

TARGETS = {"minutes": 20.0, "placements": 25, "hole_ratio": 1.08, "articulation_ratio": 1.3}


def _run(argv: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(argv, capture_output=True, text=True, check=False, env=env)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv)}: exit {proc.returncode}\n{proc.stderr[-3000:]}")
    return proc


def judge(model: KinematicModel, pool: Session) -> tuple[float, float]:
    """(mean |distance − D| of the pool's pairs, RMS tip deviation from each place's mean), mm."""
    q0, q1, _ = pool.pairs()
    p0, _ = model.tip_and_axis(q0)
    p1, _ = model.tip_and_axis(q1)
    holes = float(np.mean(np.abs(np.linalg.norm(p0 - p1, axis=1) - pool.hole_distance_mm)))
    devs = []
    for _, q in pool.spat_readings().values():
        tips, _ = model.tip_and_axis(q)
        devs.append(tips - tips.mean(axis=0))
    spread = float(np.sqrt(np.mean(np.concatenate(devs) ** 2) * 3))
    return holes, spread


def pool_for(seed: int, folder: Path, a: argparse.Namespace) -> Path:
    env = {**os.environ, "XDG_STATE_HOME": str(folder / "state")}
    path = folder / f"pool-{seed}.jsonl"
    _run(
        [
            sys.executable, "-m", "idcmm.daemon", "verify", "--emulate", "--yes",
            "--seed", str(1000 + seed), "--calibration", "preset:paper-true",
            "--locations", str(a.pool_locations), "--places", str(a.pool_places),
            "--articulations", str(a.pool_articulations), "--session", str(path),
        ],
        env,
    )  # fmt: skip
    return path


def calibrate(
    seed: int, mistakes: int, repeats: str, folder: Path, pool: Session, extra: list[str]
) -> dict[str, Any]:
    tag = f"s{seed}-m{mistakes}-r{repeats}"
    env = {**os.environ, "XDG_STATE_HOME": str(folder / f"state-{tag}")}
    session, out = folder / f"{tag}.jsonl", folder / f"{tag}-cal.json"
    argv = [
        sys.executable, "-m", "idcmm.daemon", "calibrate", "--emulate", "--yes", "--json",
        "--seed", str(seed), "--session", str(session), "--out", str(out),
        "--emulate-mistakes", str(mistakes),
        *(["--repeats", repeats] if repeats != "default" else []), *extra,
    ]  # fmt: skip
    doc = json.loads(_run(argv, env).stdout)
    bench = doc["bench"]
    true = load_preset("paper-true")
    cal_holes, cal_spread = judge(read_calibration(out), pool)
    true_holes, true_spread = judge(true, pool)
    return {
        "seed": seed,
        "mistakes": mistakes,
        "repeats": repeats,
        "estimate_min": bench["estimate"]["seconds"] / 60,
        "actual_min": bench["actual"]["seconds"] / 60,
        "clock_s": bench["actual"]["clock_s"],
        "placements": bench["actual"]["placements"],
        "planned_placements": bench["estimate"]["placements"],
        "refusals": bench["refusals"],
        "planted": bench["mistakes"],
        "all_caught": all(m["caught"] for m in bench["mistakes"]),
        "hole_mm": {"calibrated": cal_holes, "true arm": true_holes},
        "articulation_mm": {"calibrated": cal_spread, "true arm": true_spread},
        "hole_ratio": cal_holes / true_holes,
        "articulation_ratio": cal_spread / true_spread,
    }


def table(rows: list[dict[str, Any]]) -> str:
    head = (
        f"{'seed':>4} {'mist':>4} {'rep':>7} {'est min':>7} {'act min':>7} {'place':>5} "
        f"{'refused':>7} {'caught':>7} {'holes ×':>7} {'artic ×':>7}"
    )
    lines = [head]
    for r in rows:
        caught = sum(m["caught"] for m in r["planted"])
        lines.append(
            f"{r['seed']:>4} {r['mistakes']:>4} {r['repeats']:>7} {r['estimate_min']:>7.1f} "
            f"{r['actual_min']:>7.1f} {r['placements']:>5} {r['refusals']['total']:>7} "
            f"{caught:>3}/{len(r['planted']):<3} {r['hole_ratio']:>7.3f} "
            f"{r['articulation_ratio']:>7.3f}"
        )
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--mistakes", default="0,3", help="--emulate-mistakes values (0,3)")
    ap.add_argument("--repeats", default="default", help="--repeats values, 'default' for none")
    ap.add_argument("--jobs", type=int, default=2, help="runs at once (2)")
    ap.add_argument("--pool-locations", type=int, default=30)
    ap.add_argument("--pool-places", type=int, default=8)
    ap.add_argument("--pool-articulations", type=int, default=6)
    ap.add_argument("extra", nargs="*", help="more calibrate flags (after --)")
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",") if s]
    mistakes = [int(m) for m in a.mistakes.split(",") if m]
    repeats = [r for r in a.repeats.split(",") if r]
    with tempfile.TemporaryDirectory(prefix="idcmm-guided-") as tmp:
        folder = Path(tmp)
        with ThreadPoolExecutor(a.jobs) as pool_exec:
            pools = dict(
                zip(seeds, pool_exec.map(lambda s: pool_for(s, folder, a), seeds), strict=True)
            )
            read = {s: read_session(p) for s, p in pools.items()}
            jobs = [(s, m, r) for r in repeats for s in seeds for m in mistakes]
            rows = list(
                pool_exec.map(
                    lambda j: calibrate(j[0], j[1], j[2], folder, read[j[0]], a.extra), jobs
                )
            )
    ok = all(
        r["estimate_min"] <= TARGETS["minutes"]
        and r["planned_placements"] <= TARGETS["placements"]
        and r["hole_ratio"] <= TARGETS["hole_ratio"]
        and r["articulation_ratio"] <= TARGETS["articulation_ratio"]
        and r["all_caught"]
        for r in rows
    )
    doc = {"benchmark": "guided", "targets": TARGETS, "all_met": ok, "runs": rows}
    print(json.dumps(doc, indent=2))
    print()
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
