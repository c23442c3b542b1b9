"""Verification speed and figures: planning, evaluation, the emulated ``idcmmd verify`` run.

Times (best of ``--repeat``): planning a default verification (15 length
locations, 5 places × 5 articulations), evaluating both tests for two models
on a session of ``--locations`` length locations and ``--places`` × 5
articulations. Figures: both tests for the nominal, the calibrated (the
simulated paper session solved as ``idcmmd calibrate solve`` does) and the
true model on that simulated session (paper noise, no quantisation), and —
unless ``--no-emulated`` — the wall time and gains of one emulated
``idcmmd verify --emulate`` run with its defaults. Prints JSON, then a table.

    python bench/verify.py [--locations 180] [--places 30] [--repeat 3] [--no-emulated]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import best_of

from idcmm.calibration.planning.verification import plan_verification
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import SessionWriter, read_session
from idcmm.calibration.simulation.virtual_arm import VirtualArm
from idcmm.calibration.verify import verify_session


def simulated_session(path: Path, locations: int, places: int) -> None:
    """A verification session of the true arm with the paper's reading noise."""
    truth = load_preset("paper-true")
    plan = plan_verification(truth, seed=5, locations=locations, places=places, articulations=5)
    arm = VirtualArm(truth, rng=np.random.default_rng(6))
    q0, q1 = arm.insert(list(plan.length))
    with SessionWriter.create(path, hole_distance_mm=40.05, bounds_mm=(39.8, 40.2)) as w:
        for j in range(len(q0)):
            for hole, q in ((0, q0), (1, q1)):
                w.insertion(location=j, hole=hole, joint_deg=q[j], joint_std_deg=[0] * 5, samples=1)
        for p, place in enumerate(plan.spat):
            gamma = np.array([a.gamma_deg for a in place.articulations])
            for k, row in enumerate(arm.readings(gamma)):
                w.spat(place=p, articulation=k, joint_deg=row, joint_std_deg=[0] * 5, samples=1)


def emulated_run(folder: Path) -> dict[str, object]:
    from idcmm.daemon.cli import main

    out, err = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(
            ["verify", "--emulate", "--yes", "--calibration", "simulated", "--session",
             str(folder / "e.jsonl"), "--json"]  # the demonstration, not what may be installed
        )  # fmt: skip
    wall = time.perf_counter() - t0
    doc = json.loads(out.getvalue())
    return {"rc": rc, "wall_s": wall, "improvement": doc["improvement"], "figures": figures(doc)}


def figures(doc: dict) -> dict[str, dict[str, float]]:
    out = {}
    for name in doc["models"]:
        length, spat = doc["length"][name], doc["spat"][name]
        out[name] = {
            "length_max_abs_mm": length["max_abs_mm"],
            "length_mean_mm": length["mean_mm"],
            "length_std_mm": length["std_mm"],
            "spat_max_mm": spat["max_mm"],
            "spat_two_sigma_mm": spat["two_sigma_mm"],
            "spat_span_mm": spat["span_mm"],
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--locations", type=int, default=180)
    parser.add_argument("--places", type=int, default=30)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--no-emulated", action="store_true")
    args = parser.parse_args()

    from idcmm.daemon.bench.verification_flow import simulated_calibration

    truth = load_preset("paper-true")
    nominal = load_preset("paper-nominal")
    plan_s, _ = best_of(lambda: plan_verification(truth, seed=1), args.repeat)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        cal_t0 = time.perf_counter()
        calibrated = simulated_calibration(0, folder)
        cal_s = time.perf_counter() - cal_t0
        simulated_session(folder / "s.jsonl", args.locations, args.places)
        session = read_session(folder / "s.jsonl")
        models = {"nominal": nominal, "calibrated": calibrated, "true": truth}
        eval_s, v = best_of(lambda: verify_session(session, models), args.repeat)
        doc = v.to_json()  # type: ignore[attr-defined]
        result: dict[str, object] = {
            "plan_default_s": plan_s,
            "simulated_calibration_s": cal_s,
            "evaluate_s": eval_s,
            "locations": args.locations,
            "articulations": 5 * args.places,
            "simulated": figures(doc),
            "simulated_improvement": doc["improvement"],
        }
        if not args.no_emulated:
            result["emulated"] = emulated_run(folder)
    print(json.dumps(result, indent=2))
    print()
    print(f"plan (15 locations, 5 x 5 articulations)   {plan_s * 1e3:8.1f} ms")
    print(f"simulated calibration (simulate + solve)   {cal_s * 1e3:8.1f} ms")
    print(
        f"evaluate 3 models, {args.locations} locations + "
        f"{5 * args.places} articulations  {eval_s * 1e3:8.1f} ms"
    )
    head = f"{'model':<12s}{'max|E|':>9s}{'mean E':>9s}{'std E':>9s}{'SPAT max':>10s}{'2σ':>9s}"
    for label, figs in [("simulated (paper noise)", result["simulated"])] + (
        [] if args.no_emulated else [("emulated run", result["emulated"]["figures"])]  # type: ignore[index]
    ):
        print(f"\n{label}\n{head}")
        for name, f in figs.items():  # type: ignore[union-attr]
            print(
                f"{name:<12s}{f['length_max_abs_mm']:9.4f}{f['length_mean_mm']:+9.4f}"
                f"{f['length_std_mm']:9.4f}{f['spat_max_mm']:10.4f}{f['spat_two_sigma_mm']:9.4f}"
            )
    if not args.no_emulated:
        e = result["emulated"]
        gains = ", ".join(f"{k} {v:.1f}x" for k, v in e["improvement"].items())  # type: ignore[index]
        print(f"\nemulated idcmmd verify (15 + 25 readings): {e['wall_s']:.1f} s; {gains}")  # type: ignore[index]


if __name__ == "__main__":
    main()
