"""Simulator speed and accuracy: batched IK, placement planning, the paper preset.

Times (best of ``--repeat``): the batched IK for N vertical-stylus targets on
the plate (target: 1000+ placements well under a second or two), planning N
placements, seating both holes of N placements, a whole ``simulate_preset``
run (45 + 15 locations, fsync per record), and one ``DemoArm.sample`` call
(the emulator's per-packet cost). Accuracy: the largest tip error of the IK
answers, and the nominal and true models' validation hole-distance errors on
the preset's 15 and on ``--validation`` locations. Prints JSON, then a table.

    python bench/simulate.py [--n 1000] [--validation 1000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import best_of

from idcmm.calibration.ik import gamma_from_readings
from idcmm.calibration.planning.placements import plan_placements
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import read_session
from idcmm.calibration.simulation.demo_arm import DemoArm
from idcmm.calibration.simulation.experiment import simulate_preset
from idcmm.calibration.simulation.virtual_arm import VirtualArm, hole_distance_errors


def validation_errors(folder: Path) -> dict[str, tuple[float, float]]:
    q0, q1, _ = read_session(folder / "validate.jsonl").pairs()
    out = {}
    for role, name in (("nominal", "paper-nominal"), ("truth", "paper-true")):
        err = hole_distance_errors(load_preset(name), q0, q1)
        out[role] = (float(err.mean()), float(err.std()))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1000)
    parser.add_argument("--validation", type=int, default=1000)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()

    truth = load_preset("paper-true")
    arm = VirtualArm(truth, noise_deg=0.0)
    rng = np.random.default_rng(0)
    placements = plan_placements(args.n, rng, true_model=truth)
    holes = np.stack([p.holes_mm[0] for p in placements])

    ik_s, gamma = best_of(lambda: arm.solve_ik(holes, [0.0, 0.0, -1.0]), args.repeat)
    plan_s, _ = best_of(
        lambda: plan_placements(args.n, np.random.default_rng(1), true_model=truth), args.repeat
    )
    plan_alt_s, _ = best_of(
        lambda: plan_placements(
            args.n,
            np.random.default_rng(1),
            heights_mm=(30.0, 80.0),
            wrist_flip="alternate",
            true_model=truth,
        ),
        args.repeat,
    )
    insert_s, (q0, _q1) = best_of(lambda: arm.insert(placements, noise=False), args.repeat)
    tips, _ = truth.tip_and_axis(arm.readings(gamma, noise=False))
    ik_err = float(np.max(np.linalg.norm(tips - holes, axis=1)))
    seated = truth.tip_and_axis(q0)[0]
    seat_err = float(np.max(np.linalg.norm(seated - holes, axis=1)))
    assert np.allclose(gamma_from_readings(truth, q0) % 360, gamma % 360)

    with tempfile.TemporaryDirectory() as tmp:
        runs = iter(range(10_000))
        preset_s, _ = best_of(
            lambda: simulate_preset(Path(tmp) / f"p{next(runs)}", seed=0), args.repeat
        )
        paper = validation_errors(Path(tmp) / "p0")
        simulate_preset(Path(tmp) / "big", seed=0, validation=args.validation)
        big = validation_errors(Path(tmp) / "big")

    demo = DemoArm(truth, seed=0)
    calls = 20_000
    t0 = time.perf_counter()
    for k in range(calls):
        demo.sample(k * 0.001)
    demo_us = (time.perf_counter() - t0) / calls * 1e6

    result = {
        "n": args.n,
        "ik_s": ik_s,
        "ik_targets_per_s": args.n / ik_s,
        "ik_max_tip_error_mm": ik_err,
        "plan_s": plan_s,
        "plan_two_heights_alternate_wrist_s": plan_alt_s,
        "insert_both_holes_s": insert_s,
        "insert_max_tip_error_mm": seat_err,
        "simulate_preset_45_15_s": preset_s,
        "validation_15": {k: {"mean_mm": m, "std_mm": s} for k, (m, s) in paper.items()},
        f"validation_{args.validation}": {
            k: {"mean_mm": m, "std_mm": s} for k, (m, s) in big.items()
        },
        "demo_arm_sample_us": demo_us,
    }
    print(json.dumps(result, indent=2))
    print()
    rows = [
        (f"IK, {args.n} targets, s", f"{ik_s:.3f}", "< 1"),
        ("IK max tip error, mm", f"{ik_err:.1e}", "< 1e-9"),
        (f"plan {args.n} placements, s", f"{plan_s:.3f}", "< 2"),
        (f"plan {args.n}, 2 heights + alternate wrist, s", f"{plan_alt_s:.3f}", "< 2"),
        (f"seat both holes of {args.n} placements, s", f"{insert_s:.3f}", "< 1"),
        ("simulate_preset (45 + 15 + 16 repeats), s", f"{preset_s:.3f}", ""),
        (
            "validation (15), nominal mean ± std, mm",
            "{:.4f} ± {:.4f}".format(*paper["nominal"]),
            "~0.2",
        ),
        (
            "validation (15), truth mean ± std, mm",
            "{:.4f} ± {:.4f}".format(*paper["truth"]),
            "~0.03",
        ),
        (
            f"validation ({args.validation}), nominal mean ± std, mm",
            "{:.4f} ± {:.4f}".format(*big["nominal"]),
            "~0.2",
        ),
        (
            f"validation ({args.validation}), truth mean ± std, mm",
            "{:.4f} ± {:.4f}".format(*big["truth"]),
            "~0.03",
        ),
        ("DemoArm.sample, us", f"{demo_us:.1f}", ""),
    ]
    print(f"{'figure':<50}{'value':>20}{'target':>10}")
    for name, value, target in rows:
        print(f"{name:<50}{value:>20}{target:>10}")


if __name__ == "__main__":
    main()
