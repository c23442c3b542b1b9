"""Benchmark of the calibration solvers on simulated paper-preset sessions.

For several training draws (seeds; seed 0 is the paper preset) of M = 45
locations, each validated on 1000 fresh simulated placements: wall time,
cost evaluations and validation mean error of (a) SPSA as the paper
(R = 2e-6, K = 700, all 29 free), (b) SPSA with the options, (c) least
squares, (d) the default spsa+lm; the noise floor (the true model's error on
the same validation data) and each method's ratio to it. Then the number of
locations each method needs (M = 10 … 60), and the placement design (one plate
height or two; wrist turned over or not).

    python bench/calibration.py [--quick] [--json-only]

Prints one JSON document, then the same figures as readable tables.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from idcmm.calibration.model import KinematicModel, load_preset
from idcmm.calibration.session import read_session
from idcmm.calibration.simulate import VirtualArm, plan_placements, simulate_preset
from idcmm.calibration.solve import calibrate_session, validation_errors

METHODS: dict[str, dict[str, Any]] = {
    "a spsa (paper)": {"method": "spsa", "paper": True},
    "b spsa (options)": {"method": "spsa", "tuned": True},
    "c least squares": {"method": "lm"},
    "d default spsa+lm": {"method": "spsa+lm"},
}
#: Not one of the four: least squares with no prior, for the paper's claim that a
#: gradient method breaks down on nearly parallel axes (joints 2 and 3).
NO_PRIOR = {"method": "lm", "prior_weight": 0.0}


#: Validation designs: the paper's (one plate, one wrist posture, as the training
#: data) and a mixed one (two plate heights, wrist turned over every other time),
#: which exposes models that are right only where they were trained.
VALIDATION_DESIGNS: dict[str, dict[str, Any]] = {
    "paper": {},
    "mixed": {"heights_mm": (30.0, 90.0), "wrist_flip": "alternate"},
}


def validation_set(
    seed: int, n: int, truth: KinematicModel, design: dict[str, Any] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(10_000 + seed)
    placements = plan_placements(n, rng, true_model=truth, **(design or {}))
    return VirtualArm(truth, rng=rng).insert(placements)


def run_one(
    folder: Path,
    seed: int,
    locations: int,
    kwargs: dict[str, Any],
    val: dict[str, tuple[np.ndarray, np.ndarray]],
    design: dict[str, Any] | None = None,
) -> dict[str, Any]:
    out = folder / f"s{seed}-m{locations}-{abs(hash(json.dumps(design, sort_keys=True)))}"
    if not (out / "train.jsonl").exists():
        simulate_preset(out, seed=seed, locations=locations, validation=0, **(design or {}))
    session = read_session(out / "train.jsonl")
    nominal = KinematicModel.load(out / "nominal.json")
    t0 = time.perf_counter()
    cal = calibrate_session(session, nominal, seed=seed, **kwargs)
    wall = time.perf_counter() - t0
    means = {
        k: validation_errors(cal.result.x, v[0], v[1], 40.05, nominal.beta_deg)["mean_mm"]
        for k, v in val.items()
    }
    return {
        "wall_s": wall,
        "evaluations": int(sum(s.nfev for s in cal.result.stages)),
        "validation_mean_mm": means["paper"],
        "validation_mixed_mean_mm": means["mixed"],
        "stages": [
            {"method": s.method, "wall_s": s.wall_s, "evaluations": s.nfev}
            for s in cal.result.stages
        ],
    }


def parallel_axes(folder: Path, seed: int) -> dict[str, Any]:
    """Relative singular value of the weakest d2/d3 direction at the nominal and at the truth."""
    from idcmm.calibration.cost import FixtureCost
    from idcmm.calibration.model import INDEX_D
    from idcmm.calibration.solve import identifiability

    out = folder / f"s{seed}-m45-{abs(hash(json.dumps(None, sort_keys=True)))}"
    if not (out / "train.jsonl").exists():
        simulate_preset(out, seed=seed, locations=45, validation=0)
    q0, q1, _ = read_session(out / "train.jsonl").pairs()
    cost = FixtureCost.build(q0, q1)
    free = [i for i in range(29) if i != INDEX_D]
    result: dict[str, Any] = {}
    for label, model in (
        ("nominal", load_preset("paper-nominal")),
        ("truth", load_preset("paper-true")),
    ):
        ident = identifiability(cost, model.to_vector(), free)
        weak = [d for d in ident.weak if "d2" in d.name and "d3" in d.name]
        result[label] = {
            "alpha2_deg": model.joints[1].alpha_deg,
            "unidentifiable": list(ident.to_fix),
            "d2_d3_relative_singular_value": weak[-1].relative_singular_value if weak else None,
            "smallest_kept_relative_singular_value": float(
                ident.singular_values[~(ident.singular_values < 1e-12)][-1]
            ),
        }
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer draws and a smaller sweep")
    ap.add_argument("--json-only", action="store_true")
    args = ap.parse_args(argv)
    seeds = [0, 1, 2] if args.quick else [0, 1, 2, 3, 4]
    n_val = 1000
    sweep = [10, 20, 45] if args.quick else [10, 15, 20, 30, 45, 60]
    truth = load_preset("paper-true")
    nominal = load_preset("paper-nominal")
    doc: dict[str, Any] = {"seeds": seeds, "validation_placements": n_val, "locations": 45}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        vals = {
            s: {k: validation_set(s, n_val, truth, d) for k, d in VALIDATION_DESIGNS.items()}
            for s in seeds
        }

        def mean_error(model: KinematicModel, s: int, key: str) -> float:
            q0, q1 = vals[s][key]
            return validation_errors(model.to_vector(), q0, q1, 40.05, model.beta_deg)["mean_mm"]

        floors = {s: mean_error(truth, s, "paper") for s in seeds}
        mixed_floors = {s: mean_error(truth, s, "mixed") for s in seeds}
        doc["noise_floor_mm"] = floors
        doc["nominal_mm"] = {s: mean_error(nominal, s, "paper") for s in seeds}
        doc["mixed_noise_floor_mm"] = mixed_floors
        doc["mixed_nominal_mm"] = {s: mean_error(nominal, s, "mixed") for s in seeds}

        def ratios_of(runs: list[dict[str, Any]], key: str = "validation_mean_mm") -> list[float]:
            base = floors if key == "validation_mean_mm" else mixed_floors
            return [r[key] / base[s] for r, s in zip(runs, seeds, strict=True)]

        main_rows: dict[str, Any] = {}
        for name, kw in METHODS.items():
            runs = [run_one(folder, s, 45, kw, vals[s]) for s in seeds]
            ratios = ratios_of(runs)
            mixed = ratios_of(runs, "validation_mixed_mean_mm")
            main_rows[name] = {
                "median_mixed_ratio": statistics.median(mixed),
                "median_wall_s": statistics.median(r["wall_s"] for r in runs),
                "max_wall_s": max(r["wall_s"] for r in runs),
                "median_evaluations": statistics.median(r["evaluations"] for r in runs),
                "validation_mean_mm": [r["validation_mean_mm"] for r in runs],
                "ratio_to_floor": ratios,
                "median_ratio": statistics.median(ratios),
                "stages": runs[0]["stages"],
            }
        doc["methods"] = main_rows
        runs = [run_one(folder, s, 45, NO_PRIOR, vals[s]) for s in seeds]
        doc["lm_without_prior_ratio"] = ratios_of(runs)
        doc["lm_without_prior_mixed_ratio"] = ratios_of(runs, "validation_mixed_mean_mm")
        doc["parallel_axes"] = parallel_axes(folder, seeds[0])
        sweep_rows: dict[str, dict[int, float]] = {}
        for name in ("a spsa (paper)", "b spsa (options)", "c least squares", "d default spsa+lm"):
            sweep_rows[name] = {}
            for m in sweep:
                ratios = [
                    run_one(folder, s, m, METHODS[name], vals[s])["validation_mean_mm"] / floors[s]
                    for s in seeds[:3]
                ]
                sweep_rows[name][m] = statistics.median(ratios)
        doc["locations_sweep_median_ratio"] = sweep_rows
        doc["locations_needed_1_10"] = {
            name: next((m for m in sweep if r[m] <= 1.10), None) for name, r in sweep_rows.items()
        }
        designs = {
            "one plate, one wrist posture": {},
            "two plates (30, 90 mm)": {"heights_mm": (30.0, 90.0)},
            "one plate, wrist turned over (alternate)": {"wrist_flip": "alternate"},
            "two plates, wrist alternate": {"heights_mm": (30.0, 90.0), "wrist_flip": "alternate"},
        }
        design_rows: dict[str, Any] = {}
        for label, design in designs.items():
            row: dict[str, float] = {}
            for m in (20, 45):
                runs = [
                    run_one(folder, s, m, METHODS["d default spsa+lm"], vals[s], design)
                    for s in seeds[:3]
                ]
                row[f"M={m} paper-validation"] = statistics.median(
                    [r["validation_mean_mm"] / floors[s] for r, s in zip(runs, seeds, strict=False)]
                )
                row[f"M={m} mixed-validation"] = statistics.median(
                    [
                        r["validation_mixed_mean_mm"] / mixed_floors[s]
                        for r, s in zip(runs, seeds, strict=False)
                    ]
                )
            design_rows[label] = row
        doc["design_median_ratio_default"] = design_rows
    print(json.dumps(doc, indent=1, default=float))
    if not args.json_only:
        print_tables(doc)
    return 0


def print_tables(doc: dict[str, Any]) -> None:
    floors = doc["noise_floor_mm"]
    print(
        f"\nvalidation: {doc['validation_placements']} placements per draw; draws (seeds) "
        f"{doc['seeds']}; M = {doc['locations']} training locations"
    )
    print(
        "noise floor (true model) mean error, mm: "
        + ", ".join(f"{v:.4f}" for v in floors.values())
        + "; nominal: "
        + ", ".join(f"{v:.4f}" for v in doc["nominal_mm"].values())
    )
    print(
        "mixed validation (two heights, wrist alternate): floor "
        + ", ".join(f"{v:.4f}" for v in doc["mixed_noise_floor_mm"].values())
        + "; nominal: "
        + ", ".join(f"{v:.4f}" for v in doc["mixed_nominal_mm"].values())
    )
    print(
        f"\n{'method':<20}{'wall s (med/max)':>18}{'evals':>8}"
        f"{'val. mean mm (per draw)':>40}{'median ratio':>14}{'mixed ratio':>13}"
    )
    for name, r in doc["methods"].items():
        means = " ".join(f"{v:.4f}" for v in r["validation_mean_mm"])
        print(
            f"{name:<20}{r['median_wall_s']:>9.3f}/{r['max_wall_s']:<8.3f}"
            f"{r['median_evaluations']:>8.0f}{means:>40}{r['median_ratio']:>14.3f}"
            f"{r['median_mixed_ratio']:>13.3f}"
        )
    print(
        "least squares with no prior (the paper's gradient-method worry), ratio per draw: "
        + ", ".join(f"{v:.3f}" for v in doc["lm_without_prior_ratio"])
        + "; on the mixed validation: "
        + ", ".join(f"{v:.3f}" for v in doc["lm_without_prior_mixed_ratio"])
    )
    for label, row in doc["parallel_axes"].items():
        sv = row["d2_d3_relative_singular_value"]
        print(
            f"  at the {label} (alpha2 = {row['alpha2_deg']} deg): d2/d3 relative singular value "
            f"{'—' if sv is None else f'{sv:.2g}'}; held as unidentifiable: "
            + ", ".join(row["unidentifiable"])
        )
    sweep = doc["locations_sweep_median_ratio"]
    ms = list(next(iter(sweep.values())))
    print("\nmedian ratio to the noise floor by number of training locations M")
    print(f"{'method':<20}" + "".join(f"{'M=' + str(m):>9}" for m in ms) + f"{'needs':>8}")
    for name, row in sweep.items():
        need = doc["locations_needed_1_10"][name]
        print(
            f"{name:<20}"
            + "".join(f"{row[m]:>9.3f}" for m in ms)
            + f"{(str(need) if need else '>' + str(ms[-1])):>8}"
        )
    print("\nplacement design of the training data, default method, median ratio to the floor")
    rows = doc["design_median_ratio_default"]
    keys = list(next(iter(rows.values())))
    print(f"  {'training design':<42}" + "".join(f"{k:>26}" for k in keys))
    for label, row in rows.items():
        print(f"  {label:<42}" + "".join(f"{row[k]:>26.3f}" for k in keys))


if __name__ == "__main__":
    sys.exit(main())
