"""Benchmark of the robust solve: planted operator mistakes, and what the solve makes of them.

Each training session gets five mistakes (:mod:`idcmm.calibration.simulation.mistakes`,
drawn with the seed): one insertion in the wrong hole (the tip ≈ 40 mm off),
three mis-seated insertions (the ball 0.5 mm off the hole's centre along the
pair's line) and one articulation with the ball lifted 0.4 mm out of the cone
seat. The readings of a spoilt record are the true arm's at the spoilt tip,
from the record's own noisy readings (a physical mistake, not an edited
number). Four solves of each session, all judged on the same fresh held-out
readings of the true arm (``bench/calibration.py``'s ratios to the noise floor):

* **clean** — the session as simulated, no mistake;
* **robust** — the session with the mistakes, ``calibrate_session`` as
  ``idcmmd calibrate solve`` runs it (screen, exclude, refit, verdict);
* **removed** — the session with the planted records taken out (a hole pair
  goes whole): the best any exclusion can do;
* **kept** — the session with the mistakes, one plain fit of every record
  (what a solve without the screen would write).

The targets (issue 18): robust within 1.02× (holes) and 1.03× (articulation,
largest deviation) of removed; every mistake named; the written calibration
accepted. Scenarios: the guided design with a continuous sensor (the one the
solver's defaults were chosen on), the same with a 3DX's encoders
(16384/16384/8192/4096/4096 counts per revolution; held-out readings quantised
the same way), each also with 4 repeats per hole instead of 16, and the independent
generator of ``bench/calibration.py``
(another arm, Student-t noise, 2¹⁶ counts, no repeats; nothing was tuned on it).
Then the under-determined design: 3 locations, no repeats, no articulations,
which must be refused (exit 1 from the command line, nothing written).

    python bench/calibration_mistakes.py [--quick] [--json-only]

Prints one JSON document, then the same figures as readable tables.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from calibration import Independent, another_arm, figures, held_out, ratios
from idcmm.calibration.files import write_calibration
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import Session, read_session
from idcmm.calibration.simulation.experiment import simulate_preset
from idcmm.calibration.simulation.mistakes import (
    Mistake,
    choose_mistakes,
    plant_mistakes,
    rewrite_session,
    without_mistakes,
)
from idcmm.calibration.solver.calibrate import Calibration, DesignRefused, calibrate_session
from idcmm.calibration.solver.fit import fit
from idcmm.calibration.solver.noise import THREEDX_COUNTS_PER_REV, noise_from_session
from idcmm.daemon.cli import main as idcmmd

SCENARIOS = (
    "guided, continuous",
    "guided, continuous, 4 repeats",
    "guided, 3DX encoders",
    "guided, 3DX encoders, 4 repeats",
    "independent",
)


def training(
    scenario: str, seed: int, folder: Path, n_val: int
) -> tuple[Path, KinematicModel, dict[str, Any]]:
    """A training session, its true arm, and held-out readings of that arm."""
    out = folder / f"{scenario.replace(' ', '').replace(',', '-')}-{seed}"
    if scenario == "independent":
        arm = another_arm(seed)
        gen = Independent(arm, 70_000 + seed)
        out.mkdir(parents=True)
        gen.write(out / "train.jsonl", 45, 4)
        return out / "train.jsonl", arm, gen.validation(n_val // 2)
    counts = THREEDX_COUNTS_PER_REV if "3DX" in scenario else None
    simulate_preset(
        out, seed=seed, design="guided", validation=0, held_out_places=0, counts_per_rev=counts
    )
    truth = load_preset("paper-true")
    train = out / "train.jsonl"
    if scenario.endswith("4 repeats"):  # the same session with 4 of its 16 repeats per hole
        train = rewrite_session(read_session(train), out / "four.jsonl", max_repeats=4).path
    return Path(train), truth, held_out(truth, seed, n_val, counts)


def kept_fit(session: Session, nominal: KinematicModel) -> np.ndarray:
    """One plain fit of every record (no screen): what the mistakes do left in."""
    q0, q1, _ = session.pairs(validation=False)
    spat = {p: q for p, (_, q) in session.spat_readings().items()}
    return fit(q0, q1, nominal, spat=spat, noise=noise_from_session(session)[0], rng=0).x


def named(cal: Calibration) -> set[tuple[str, int, int]]:
    """The records a solve left out: ('pair', location, -1) or ('art', place, articulation)."""
    out = set()
    for o in cal.outliers:
        if o["kind"] == "hole pair":
            out.add(("pair", int(o["location"]), -1))
        else:
            out.add(("art", int(o["place"]), int(o["articulation"])))
    return out


def planted_ids(mistakes: list[Mistake]) -> set[tuple[str, int, int]]:
    return {
        ("art", m.where, m.which) if m.is_articulation else ("pair", m.where, -1) for m in mistakes
    }


def dominant(cal: Calibration) -> dict[str, str]:
    """Which part of the noise budget is largest, per term (resolution, repeatability, seating)."""
    out = {}
    for b in cal.budget:
        parts = {
            "resolution": float(np.sqrt(np.sum(np.square(b.resolution)))),
            "repeatability": float(np.sqrt(np.sum(np.square(b.repeatability)))),
            "seating": b.seating,
        }
        top = max(parts, key=lambda k: parts[k])
        out[b.term] = f"{top} ({parts[top] / b.total:.0%} of the sd)"
    return out


def case(scenario: str, seed: int, folder: Path, n_val: int) -> dict[str, Any]:
    nominal = load_preset("paper-nominal")
    path, truth, val = training(scenario, seed, folder, n_val)
    src = read_session(path)
    rng = np.random.default_rng(900 + seed)
    planted = choose_mistakes(src, truth, rng)
    bad = plant_mistakes(src, path.with_name("bad.jsonl"), truth, planted, rng)
    removed = without_mistakes(bad, path.with_name("removed.jsonl"), planted)
    floor = figures(truth.to_vector(), truth, val)
    t0 = time.perf_counter()
    solves = {
        "clean": calibrate_session(src, nominal, seed=seed),
        "robust": calibrate_session(bad, nominal, seed=seed),
        "removed": calibrate_session(removed, nominal, seed=seed),
    }
    wall = time.perf_counter() - t0
    r = {k: ratios(figures(c.result.x, nominal, val), floor) for k, c in solves.items()}
    r["kept"] = ratios(figures(kept_fit(bad, nominal), nominal, val), floor)
    r["nominal"] = ratios(figures(nominal.to_vector(), nominal, val), floor)
    got, want = named(solves["robust"]), planted_ids(planted)
    return {
        "scenario": scenario,
        "seed": seed,
        "ratio": r,
        "robust_over_removed": {
            k: r["robust"][k] / r["removed"][k] for k in ("hole", "spat_max", "spat_2s")
        },
        "planted": [
            {"kind": m.kind.value, "where": m.where, "which": m.which, "shift_mm": m.shift_mm}
            for m in planted
        ],
        "caught": len(want & got),
        "missed": sorted(want - got),
        "false_alarms": sorted(got - want),
        "clean_false_alarms": sorted(named(solves["clean"])),
        "refused": {k: c.refusal() for k, c in solves.items()},
        "noise_source": solves["clean"].result.joint_noise["source"],
        "dominant_noise": dominant(solves["clean"]),
        "chi2_clean": solves["clean"].verdict.consistency.to_json()
        if solves["clean"].verdict
        else None,
        "wall_s_three_solves": wall,
    }


def under_determined(folder: Path) -> dict[str, Any]:
    """3 locations, no repeats, no articulations: refused by the solve and by the command."""
    simulate_preset(folder / "u", seed=0, design="guided", validation=0, held_out_places=0)
    src = read_session(folder / "u" / "train.jsonl")
    keep = {(loc, h) for loc in (0, 1, 2) for h in (0, 1)}
    small = rewrite_session(
        src,
        folder / "three.jsonl",
        drop=set(src.insertions) - keep,
        repeats=False,
        articulations=False,
    )
    nominal = load_preset("paper-nominal")
    try:
        calibrate_session(small, nominal)
        message = None
    except DesignRefused as exc:
        message = str(exc)
    write_calibration(nominal, folder / "nominal.json")
    out = folder / "three-cal.json"
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = idcmmd(
            ["calibrate", "solve", str(small.path), "--nominal", str(folder / "nominal.json"),
             "--out", str(out)]
        )  # fmt: skip
    return {
        "refused": message is not None,
        "message": message,
        "exit_code": code,
        "file_written": out.exists(),
    }


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    def med(part: str, key: str) -> float:
        return statistics.median(r["ratio"][part][key] for r in rows)

    return {
        "seeds": [r["seed"] for r in rows],
        "median_ratio": {
            part: {k: med(part, k) for k in ("hole", "spat_max", "spat_2s")}
            for part in ("nominal", "kept", "clean", "robust", "removed")
        },
        "robust_over_removed_max": {
            k: max(r["robust_over_removed"][k] for r in rows) for k in ("hole", "spat_max")
        },
        "caught": sum(r["caught"] for r in rows),
        "planted": sum(len(r["planted"]) for r in rows),
        "false_alarms": sum(len(r["false_alarms"]) for r in rows),
        "clean_false_alarms": sum(len(r["clean_false_alarms"]) for r in rows),
        "robust_refused": sum(r["refused"]["robust"] is not None for r in rows),
        "clean_refused": sum(r["refused"]["clean"] is not None for r in rows),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 seeds, 300 validation placements")
    ap.add_argument("--json-only", action="store_true", help="print the JSON document only")
    args = ap.parse_args(argv)
    seeds = [0, 1] if args.quick else [0, 1, 2]
    n_val = 300 if args.quick else 600
    t0 = time.perf_counter()
    doc: dict[str, Any] = {"seeds": seeds, "validation_placements": n_val, "cases": []}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for scenario in SCENARIOS:
            for s in seeds:
                doc["cases"].append(case(scenario, s, folder, n_val))
        doc["under_determined"] = under_determined(folder)
    doc["summary"] = {
        sc: summary([r for r in doc["cases"] if r["scenario"] == sc]) for sc in SCENARIOS
    }
    doc["wall_s"] = time.perf_counter() - t0
    print(json.dumps(doc, indent=1, default=float))
    if not args.json_only:
        print_tables(doc)
    return 0


def print_tables(doc: dict[str, Any]) -> None:
    print(
        "\nratios to the true arm on the same held-out readings (hole / articulation max / "
        f"articulation 2σ), median over seeds {doc['seeds']}"
    )
    head = f"{'scenario':<34}{'solve':<10}{'hole':>8}{'art max':>9}{'art 2σ':>8}"
    print(head)
    for sc, s in doc["summary"].items():
        for part in ("nominal", "kept", "clean", "robust", "removed"):
            m = s["median_ratio"][part]
            print(f"{sc:<34}{part:<10}{m['hole']:>8.3f}{m['spat_max']:>9.3f}{m['spat_2s']:>8.3f}")
    print(
        f"\n{'scenario':<34}{'robust/removed max':>20}{'caught':>10}{'false':>7}"
        f"{'clean false':>12}{'refused':>9}"
    )
    for sc, s in doc["summary"].items():
        w = s["robust_over_removed_max"]
        ratio = f"{w['hole']:.3f} / {w['spat_max']:.3f}"
        refused = f"{s['robust_refused']}+{s['clean_refused']}"
        print(
            f"{sc:<34}{ratio:>20}{s['caught']:>5} of {s['planted']:<2}{s['false_alarms']:>7}"
            f"{s['clean_false_alarms']:>12}{refused:>9}"
        )
    print("  (targets: robust/removed ≤ 1.02 holes, ≤ 1.03 articulation; refused: robust+clean)")
    for r in doc["cases"]:
        if r["seed"] == doc["seeds"][0]:
            print(f"noise, {r['scenario']}: {r['noise_source']}; dominant: {r['dominant_noise']}")
    u = doc["under_determined"]
    print(
        f"\n3 locations, no repeats: refused {u['refused']}, exit {u['exit_code']}, file written "
        f"{u['file_written']}\n  {u['message']}"
    )
    print(f"\nbenchmark wall time {doc['wall_s']:.1f} s")


if __name__ == "__main__":
    sys.exit(main())
