"""Kinematic model throughput and single-reading latency.

Batch: ``KinematicModel.tip_and_axis`` on N = 100 000 readings (target
≥ 1 M points/s). Single: the daemon's per-packet call ``tip_and_axis_one``
on one (5,) reading (target ≤ 20 µs), beside the batch path called with
N = 1 as the baseline it replaces. Prints JSON, then a readable table.

    python bench/model.py [--n 100000] [--repeat 7]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from idcmm.calibration.presets import load_preset


def best_of(fn, repeat: int, number: int) -> float:
    """Best mean seconds per call over ``repeat`` runs of ``number`` calls."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100_000)
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args()

    model = load_preset("paper-true")
    rng = np.random.default_rng(0)
    q = rng.uniform(0, 360, (args.n, 5))
    one = tuple(float(v) for v in q[0])
    one_arr = q[0]

    batch_s = best_of(lambda: model.tip_and_axis(q), args.repeat, 3)
    fast_s = best_of(lambda: model.tip_and_axis_one(one), args.repeat, 20_000)
    numpy_one_s = best_of(lambda: model.tip_and_axis(one_arr), args.repeat, 2_000)

    tips, axes = model.tip_and_axis(q[:1000])
    worst = 0.0
    for k in range(1000):
        tip, axis = model.tip_and_axis_one(tuple(q[k]))
        worst = max(worst, float(np.abs(np.subtract(tip, tips[k])).max()))
        worst = max(worst, float(np.abs(np.subtract(axis, axes[k])).max()))
    result = {
        "n": args.n,
        "batch_points_per_s": args.n / batch_s,
        "batch_target_points_per_s": 1e6,
        "single_fast_path_us": fast_s * 1e6,
        "single_target_us": 20.0,
        "single_numpy_path_us": numpy_one_s * 1e6,
        "fast_path_speedup_vs_numpy_n1": numpy_one_s / fast_s,
        "fast_vs_batch_max_abs_diff": float(worst),
        "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE"),
    }
    print(json.dumps(result, indent=2))
    print()
    print(f"{'figure':<44}{'value':>16}{'target':>12}")
    print(
        f"{f'batch throughput (N={args.n}), points/s':<44}{result['batch_points_per_s']:>16,.0f}"
        f"{'>= 1,000,000':>12}"
    )
    print(
        f"{'single reading, fast path, us':<44}{result['single_fast_path_us']:>16.2f}{'<= 20':>12}"
    )
    print(
        f"{'single reading, numpy batch path N=1, us':<44}{result['single_numpy_path_us']:>16.2f}"
        f"{'baseline':>12}"
    )
    print(
        f"{'fast path speed-up over numpy N=1':<44}"
        f"{result['fast_path_speedup_vs_numpy_n1']:>15.1f}x"
    )
    print(f"{'max |fast - batch| over 1000 readings':<44}{worst:>16.2e}{'<= 1e-12':>12}")


if __name__ == "__main__":
    main()
