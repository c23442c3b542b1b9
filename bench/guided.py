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
mistake was caught. Targets (issue 18), for every cell (the default 8 repeat
pairs, 4 and 16 alike): ≤ 20 min planned by the time model and ≤ 25
placements, holes ≤ 1.08×, articulation ≤ 1.3×, every mistake caught. A
design over 20 min is trimmed by ``--bench-minutes`` (its ``bench.budget``
says what went; the table's ``trimmed`` column).

    python bench/guided.py [--seeds 0,1,2,3,4] [--mistakes 0,3] [--repeats 4,8,16]
                           [--jobs 2] [-- extra calibrate flags]

Thirty calibrations and five pools take about 6 minutes on 2 cores (most of
it the emulated arm's still windows).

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


#: A run whose emulated arm stopped streaming (a machine loaded by other work) is run again.
STALLED = "the device stopped answering"


def _run(
    argv: list[str], env: dict[str, str], files: list[Path], ok: tuple[int, ...] = (0,)
) -> subprocess.CompletedProcess[str]:
    """Run; a stalled run (:data:`STALLED`) once more from scratch (its ``files`` removed)."""
    for _ in range(3):
        for f in files:
            f.unlink(missing_ok=True)
        proc = subprocess.run(argv, capture_output=True, text=True, check=False, env=env)
        if STALLED not in proc.stderr:
            break
        print(f"stalled, again: {' '.join(argv[3:6])} …", file=sys.stderr)
    if proc.returncode not in ok:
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
        [path],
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
    proc = _run(
        argv, env, [session, out], ok=(0, 1)
    )  # 1: the solve refused the calibration (say why)
    doc = json.loads(proc.stdout)
    bench = doc["bench"]
    true_holes, true_spread = judge(load_preset("paper-true"), pool)
    if proc.returncode == 0:
        cal_holes, cal_spread = judge(read_calibration(out), pool)
        written = "written"
    else:
        cal_holes = cal_spread = None
        said = [x for x in proc.stderr.splitlines() if x.startswith("idcmmd calibrate: ")]
        written = "refused: " + (said[0].partition(": ")[2] if said else "(no reason given)")
    return {
        "seed": seed,
        "mistakes": mistakes,
        "repeats": repeats,
        "estimate_min": bench["estimate"]["seconds"] / 60,
        "actual_min": bench["actual"]["seconds"] / 60,
        "clock_s": bench["actual"]["clock_s"],
        "placements": bench["actual"]["placements"],
        "planned_placements": bench["estimate"]["placements"],
        "trimmed": (bench.get("budget") or {}).get("trimmed", {}),
        "refusals": bench["refusals"],
        "planted": bench["mistakes"],
        "all_caught": all(m["caught"] for m in bench["mistakes"]),
        "false_refusals": false_refusals(read_session(session), bench["mistakes"]),
        "calibration": written,
        "hole_mm": {"calibrated": cal_holes, "true arm": true_holes},
        "articulation_mm": {"calibrated": cal_spread, "true arm": true_spread},
        "hole_ratio": None if cal_holes is None else cal_holes / true_holes,
        "articulation_ratio": None if cal_spread is None else cal_spread / true_spread,
    }


def false_refusals(session: Session, planted: list[dict[str, Any]]) -> int:
    """Refusals at steps where no mistake was planted (a careful operator asked again)."""
    at = set()
    for m in planted:
        where = (m["place"], m["articulation"]) if m["record"] == "spat" else (
            m["location"], m["hole"])  # fmt: skip
        at.add((m["record"], *where))
    return sum(
        (r.refused, r.location, r.articulation if r.refused == "spat" else r.hole) not in at
        for r in session.refusals
    )


def _range(values: Any) -> list[float] | None:
    found = [v for v in values if v is not None]
    return [min(found), max(found)] if found else None


def summary(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (mistakes, repeats): the worst figures over the seeds."""
    out = []
    for key in sorted({(r["mistakes"], r["repeats"]) for r in rows}):
        group = [r for r in rows if (r["mistakes"], r["repeats"]) == key]
        out.append({
            "mistakes": key[0], "repeats": key[1], "seeds": len(group),
            "estimate_min": _range(r["estimate_min"] for r in group),
            "actual_min": _range(r["actual_min"] for r in group),
            "planned_placements": _range(r["planned_placements"] for r in group),
            "placements": _range(r["placements"] for r in group),
            "solves_refused": sum(r["calibration"] != "written" for r in group),
            "hole_ratio": _range(r["hole_ratio"] for r in group),
            "articulation_ratio": _range(r["articulation_ratio"] for r in group),
            "planted": sum(len(r["planted"]) for r in group),
            "caught": sum(m["caught"] for r in group for m in r["planted"]),
            "false_refusals": sum(r["false_refusals"] for r in group),
        })  # fmt: skip
    return out


def table(rows: list[dict[str, Any]]) -> str:
    head = (
        f"{'seed':>4} {'mist':>4} {'rep':>7} {'est min':>7} {'act min':>7} {'place':>5} "
        f"{'refused':>7} {'false':>5} {'caught':>7} {'holes ×':>7} {'artic ×':>7}  trimmed"
    )
    lines = [head]
    for r in rows:
        caught = sum(m["caught"] for m in r["planted"])
        lines.append(
            f"{r['seed']:>4} {r['mistakes']:>4} {r['repeats']:>7} {r['estimate_min']:>7.1f} "
            f"{r['actual_min']:>7.1f} {r['placements']:>5} {r['refusals']['total']:>7} "
            f"{r['false_refusals']:>5} {caught:>3}/{len(r['planted']):<3} "
            + (
                f"{r['hole_ratio']:>7.4f} {r['articulation_ratio']:>7.4f}"
                if r["hole_ratio"] is not None
                else f"  {r['calibration']}"
            )
            + "  "
            + (", ".join(f"{k} −{n}" for k, n in r["trimmed"].items()) or "—")
        )
    return "\n".join(lines)


def _span(pair: list[float] | None, fmt: str) -> str:
    if pair is None:
        return "—"
    lo, hi = (format(v, fmt) for v in pair)
    return lo if lo == hi else f"{lo}–{hi}"


def cells(summary_rows: list[dict[str, Any]]) -> str:
    """Per (repeats, mistakes) over the seeds: the ranges of each figure."""
    lines = ["repeats | mistakes | planned min | taken min | placements | holes × true | "
             "articulation × true | caught | false refusals | refused solves"]  # fmt: skip
    for c in sorted(summary_rows, key=lambda c: (str(c["repeats"]), c["mistakes"])):
        caught = f"{c['caught']}/{c['planted']}" if c["planted"] else "—"
        lines.append(" | ".join([
            str(c["repeats"]), str(c["mistakes"]), _span(c["estimate_min"], ".1f"),
            _span(c["actual_min"], ".1f"), _span(c["placements"], ".0f"),
            _span(c["hole_ratio"], ".4f"), _span(c["articulation_ratio"], ".4f"), caught,
            str(c["false_refusals"]), str(c["solves_refused"]),
        ]))  # fmt: skip
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--mistakes", default="0,3", help="--emulate-mistakes values (0,3)")
    ap.add_argument(
        "--repeats", default="4,8,16", help="--repeats values, 'default' for none (4,8,16)"
    )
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
        r["calibration"] == "written"
        and r["all_caught"]
        and r["estimate_min"] <= TARGETS["minutes"]
        and r["planned_placements"] <= TARGETS["placements"]
        and r["hole_ratio"] <= TARGETS["hole_ratio"]
        and r["articulation_ratio"] <= TARGETS["articulation_ratio"]
        for r in rows
    )
    doc = {"benchmark": "guided", "targets": TARGETS, "all_met": ok, "summary": summary(rows),
           "runs": rows}  # fmt: skip
    print(json.dumps(doc, indent=2))
    print()
    print(table(rows))
    print()
    print(cells(doc["summary"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
