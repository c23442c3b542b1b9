"""Benchmark of the calibration: hole distance and articulation spread against the true arm.

For each training draw (seed) a session is simulated, solved, and the result
measured on readings it never saw, taken by the same true arm:

* hole ratio: the mean |D − |p⁰ − p¹|| over 1000 fresh cuboid placements (two
  plate heights, the wrist turned over at every other one) divided by the
  true arm's on the same readings (the noise floor);
* articulation ratio: the largest tip deviation from its place's mean (and
  2σ, as ``idcmmd verify``) over 6 held-out cone-seat places of 8
  articulations at four heights, divided by the true arm's on the same
  readings.

Sections: (1) the default design (the guided calibration's: two heights, the
wrist turned over, 4 × 8 cone-seat articulations), seeds 0–4, for the default
``spsa+lm``, least squares alone, SPSA alone and the paper's SPSA;
(2) holes only and the paper's design beside it (default method); (3)
sessions our simulator did not write: an independent generator in this file
(another true arm drawn around Table 2, per-joint Student-t noise with encoder
quantisation, the cuboid on tilted plates at random heights, random wrist
postures, cone seats at random places, no repeat records) — the solver's
defaults were chosen on none of these; (4) the wall time of the whole
``idcmmd calibrate solve`` command beside the interpreter's start-up.
Planted operator mistakes (a wrong hole, mis-seats, a lifted ball) and the
under-determined design are ``bench/calibration_mistakes.py``.

    python bench/calibration.py [--quick] [--json-only]

Prints one JSON document, then the same figures as readable tables. The
machine may be shared: times are medians, with a baseline from the same run.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from _common import best_of

from idcmm.calibration.fixture import PAPER_BOUNDS_MM, PAPER_HOLE_DISTANCE_MM
from idcmm.calibration.ik import wrap_clearance
from idcmm.calibration.model import INDEX_D, PARAMETER_NAMES, KinematicModel
from idcmm.calibration.planning.articulations import plan_cone_seats
from idcmm.calibration.planning.placements import plan_placements
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import SessionWriter, read_session
from idcmm.calibration.simulation.experiment import simulate_preset
from idcmm.calibration.simulation.virtual_arm import VirtualArm
from idcmm.calibration.solver.calibrate import calibrate_session
from idcmm.calibration.solver.fit import FitOptions, Method
from idcmm.calibration.solver.heldout import validation_errors
from idcmm.calibration.verify import spat_test

METHODS: dict[str, FitOptions] = {
    "default spsa+lm": FitOptions(),
    "least squares": FitOptions(method=Method.LM),
    "spsa alone": FitOptions(method=Method.SPSA),
    "paper (--paper)": FitOptions(method=Method.PAPER),
}
DESIGNS: dict[str, dict[str, Any]] = {
    "guided (default)": {"design": "guided"},
    "guided, holes only": {"design": "guided", "places": 0},
    "paper (one plate, one posture)": {"design": "paper"},
}
D = PAPER_HOLE_DISTANCE_MM
HELD_OUT_HEIGHTS = (30.0, 55.0, 80.0, 110.0)


# ----------------------------------------------------------------- validation data
def held_out(
    truth: KinematicModel, seed: int, n: int, counts_per_rev: tuple[int, ...] | None = None
) -> dict[str, Any]:
    """Fresh hole pairs and cone-seat places read by ``truth`` (never trained on), with its
    encoders' ``counts_per_rev`` if it has them (the arm's own readings)."""
    rng = np.random.default_rng(10_000 + seed)
    arm = VirtualArm(truth, counts_per_rev=counts_per_rev, rng=rng)
    placements = plan_placements(
        n, rng, heights_mm=(30.0, 80.0), wrist_flip="alternate", true_model=truth
    )
    q0, q1 = arm.insert(placements)
    seats = plan_cone_seats(truth, places=6, seed=20_000 + seed, heights_mm=HELD_OUT_HEIGHTS)
    places = {
        k: arm.readings(np.array([a.gamma_deg for a in p.articulations]))
        for k, p in enumerate(seats)
    }
    return {"q0": q0, "q1": q1, "places": places}


def figures(x: np.ndarray, model: KinematicModel, val: dict[str, Any]) -> dict[str, float]:
    m = KinematicModel.from_vector(x, beta_deg=model.beta_deg)
    holes = validation_errors(x, val["q0"], val["q1"], D, model.beta_deg)
    spat = spat_test(m, val["places"])
    return {
        "hole_mm": holes["mean_mm"],
        "spat_max_mm": spat.max_mm,
        "spat_2s_mm": spat.two_sigma_mm,
    }


def ratios(got: dict[str, float], floor: dict[str, float]) -> dict[str, float]:
    return {
        "hole": got["hole_mm"] / floor["hole_mm"],
        "spat_max": got["spat_max_mm"] / floor["spat_max_mm"],
        "spat_2s": got["spat_2s_mm"] / floor["spat_2s_mm"],
    }


def solve(train: Path, nominal: KinematicModel, options: FitOptions, seed: int) -> Any:
    session = read_session(train)
    t0 = time.perf_counter()
    cal = calibrate_session(session, nominal, options, seed=seed)
    return cal, time.perf_counter() - t0


def run_case(
    train: Path,
    truth: KinematicModel,
    nominal: KinematicModel,
    val: dict[str, Any],
    options: FitOptions,
    seed: int,
) -> dict[str, Any]:
    cal, wall = solve(train, nominal, options, seed)
    floor = figures(truth.to_vector(), truth, val)
    got = figures(cal.result.x, nominal, val)
    hz = PARAMETER_NAMES.index("hz")
    return {
        "ratio": ratios(got, floor),
        "nominal_ratio": ratios(figures(nominal.to_vector(), nominal, val), floor),
        "floor": floor,
        "wall_s": wall,
        "success": bool(cal.result.success),
        "hz_error_mm": float(cal.result.x[hz] - truth.tip_mm[2]),
        "hz_held": "hz" in cal.result.fixed,
        "stages": [
            {"method": s.method, "before": s.cost_before, "after": s.cost_after, "wall_s": s.wall_s}
            for s in cal.result.stages
        ],
        "noise_source": cal.result.joint_noise["source"],
    }


# ------------------------------------------------------- an independent generator
def another_arm(seed: int) -> KinematicModel:
    """Table 2 moved by random amounts about the prior's size (another arm of the same kind)."""
    rng = np.random.default_rng(50_000 + seed)
    x = load_preset("paper-true").to_vector()
    step = {"a": 0.5, "alpha": 0.3, "d": 0.5, "e": 0.3, "f": 0.003, "h": 0.5}
    for i, name in enumerate(PARAMETER_NAMES):
        key = next((k for k in ("alpha", "a", "d", "e", "f", "h") if name.startswith(k)), None)
        if key is not None and name not in ("d1", "e1", "D"):
            x[i] += rng.normal(0.0, step[key])
    x[PARAMETER_NAMES.index("hz")] += rng.normal(0.0, 1.0)
    x[INDEX_D] = D
    return KinematicModel.from_vector(x)


class Independent:
    """Sessions written without our simulator's placements or noise model.

    The cuboid sits on plates tilted up to 15° at random heights 20–110 mm,
    anywhere 200–420 mm out within ±60° of straight ahead, the wrist posture
    drawn at random; each reading has Student-t (5 degrees of freedom) noise,
    a different standard deviation per joint, then 2¹⁶ counts per turn. Cone
    seats: random places, the stylus tilted uniformly up to 30° toward
    uniform bearings. No repeat records.
    """

    SIGMA = np.array([0.005, 0.003, 0.0035, 0.0045, 0.006])
    COUNTS = 65536

    def __init__(self, truth: KinematicModel, seed: int) -> None:
        self.truth = truth
        self.rng = np.random.default_rng(seed)
        self.arm = VirtualArm(truth, noise_deg=0.0)

    def _noisy(self, gamma: np.ndarray) -> np.ndarray:
        theta = self.arm.readings(gamma, noise=False)
        t = self.rng.standard_t(5, theta.shape) / math.sqrt(5 / 3)
        theta = theta + t * self.SIGMA
        step = 360.0 / self.COUNTS
        return np.mod(np.round(theta / step) * step, 360.0)

    def _ik(self, points: np.ndarray, axes: np.ndarray, flips: np.ndarray) -> np.ndarray | None:
        try:
            g = self.arm.solve_ik(points, axes, wrist_flipped=flips)
        except ValueError:
            return None
        return g if np.all(wrap_clearance(self.truth, g) > 1.0) else None

    def pairs(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        q0, q1 = [], []
        while len(q0) < n:
            r, b = self.rng.uniform(200.0, 420.0), np.radians(self.rng.uniform(-60.0, 60.0))
            centre = np.array([r * np.cos(b), r * np.sin(b), self.rng.uniform(20.0, 110.0)])
            tilt, tb = np.radians(self.rng.uniform(0.0, 15.0)), self.rng.uniform(0.0, 2 * np.pi)
            axis = np.array([np.sin(tilt) * np.cos(tb), np.sin(tilt) * np.sin(tb), -np.cos(tilt)])
            side = np.cross(axis, self.rng.normal(size=3))
            side /= np.linalg.norm(side)
            holes = np.stack((centre - side * D / 2, centre + side * D / 2))
            flip = bool(self.rng.integers(2))
            g = self._ik(holes, np.stack((axis, axis)), np.array([flip, flip]))
            if g is None:
                continue
            theta = self.arm.readings(g, noise=False)
            if np.any(np.abs(theta[0] - theta[1]) > 170.0):
                continue
            q = self._noisy(g)
            q0.append(q[0])
            q1.append(q[1])
        return np.array(q0), np.array(q1)

    def seats(self, n_places: int, n_art: int = 8) -> dict[int, np.ndarray]:
        out: dict[int, np.ndarray] = {}
        while len(out) < n_places:
            r, b = self.rng.uniform(240.0, 380.0), np.radians(self.rng.uniform(-50.0, 50.0))
            point = np.array([r * np.cos(b), r * np.sin(b), self.rng.uniform(25.0, 110.0)])
            kept: list[np.ndarray] = []
            flips_seen: set[bool] = set()
            for _ in range(6 * n_art):
                tilt = np.radians(self.rng.uniform(0.0, 30.0))
                tb = self.rng.uniform(0.0, 2 * np.pi)
                axis = np.array(
                    [np.sin(tilt) * np.cos(tb), np.sin(tilt) * np.sin(tb), -np.cos(tilt)]
                )
                flip = bool(self.rng.integers(2))
                g = self._ik(point[None], axis[None], np.array([flip]))
                if g is None:
                    continue
                theta = self.arm.readings(g, noise=False)[0]
                if kept and np.any(np.abs(theta - self.arm.readings(kept[0])[0]) > 170.0):
                    continue
                kept.append(g)
                flips_seen.add(flip)
                if len(kept) == n_art:
                    break
            if len(kept) == n_art and len(flips_seen) == 2:
                out[len(out)] = self._noisy(np.vstack(kept))
        return out

    def write(self, path: Path, n: int, n_places: int) -> None:
        q0, q1 = self.pairs(n)
        seats = self.seats(n_places)
        zero = [0.0] * 5
        counts = (self.COUNTS,) * 5  # recorded, as a real arm's session does
        with SessionWriter.create(
            path, hole_distance_mm=D, bounds_mm=PAPER_BOUNDS_MM, counts_per_rev=counts
        ) as w:
            for j in range(n):
                for hole, q in ((0, q0[j]), (1, q1[j])):
                    w.insertion(location=j, hole=hole, joint_deg=q, joint_std_deg=zero, samples=30)
            for place, q in seats.items():
                for k, row in enumerate(q):
                    w.spat(
                        place=place, articulation=k, joint_deg=row, joint_std_deg=zero, samples=30
                    )

    def validation(self, n: int) -> dict[str, Any]:
        q0, q1 = self.pairs(n)
        return {"q0": q0, "q1": q1, "places": self.seats(6)}


# ---------------------------------------------------------------------------- main
def command_time(train: Path, nominal: Path, out: Path, repeat: int) -> dict[str, float]:
    """Shortest wall time of the whole ``idcmmd calibrate solve``, beside two baselines.

    The baselines, from the same run: a bare interpreter, and one that only
    imports the solver (numpy, scipy, pydantic): what no solve can avoid.
    """
    exe = sys.executable

    def timed(argv: list[str]) -> float:
        def once() -> None:
            out.unlink(missing_ok=True)  # a fresh --out each time
            subprocess.run(argv, check=True, capture_output=True)

        return best_of(once, repeat)[0]

    solve_argv = [exe, "-m", "idcmm.daemon", "calibrate", "solve", str(train)]
    solve_argv += ["--nominal", str(nominal), "--out", str(out)]
    return {
        "command_s": timed(solve_argv),
        "python_startup_s": timed([exe, "-c", "pass"]),
        "import_solver_s": timed(
            [exe, "-c", "import idcmm.calibration.solver.report, idcmm.calibration.session"]
        ),
    }


def in_process_time(train: Path, nominal: KinematicModel, repeat: int) -> dict[str, float]:
    """Shortest in-process solve time of each method on one session (read once)."""
    session = read_session(train)
    out = {}
    for name, opts in METHODS.items():
        out[name] = best_of(lambda o=opts: calibrate_session(session, nominal, o), repeat)[0]
    return out


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    def col(key: str) -> list[float]:
        return [r["ratio"][key] for r in rows]

    return {
        "hole_ratio": col("hole"),
        "hole_ratio_median": statistics.median(col("hole")),
        "spat_max_ratio": col("spat_max"),
        "spat_max_ratio_median": statistics.median(col("spat_max")),
        "spat_2s_ratio": col("spat_2s"),
        "spat_2s_ratio_median": statistics.median(col("spat_2s")),
        "nominal_hole_ratio_median": statistics.median(r["nominal_ratio"]["hole"] for r in rows),
        "nominal_spat_max_ratio_median": statistics.median(
            r["nominal_ratio"]["spat_max"] for r in rows
        ),
        "wall_s_median": statistics.median(r["wall_s"] for r in rows),
        "wall_s_max": max(r["wall_s"] for r in rows),
        "all_converged": all(r["success"] for r in rows),
        "hz_error_mm": [None if r["hz_held"] else r["hz_error_mm"] for r in rows],
        "stages_first_seed": rows[0]["stages"],
        "noise_source": rows[0]["noise_source"],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 draws, 300 validation placements")
    ap.add_argument("--json-only", action="store_true", help="print the JSON document only")
    args = ap.parse_args(argv)
    seeds = [0, 1, 2] if args.quick else [0, 1, 2, 3, 4]
    n_val = 300 if args.quick else 1000
    truth, nominal = load_preset("paper-true"), load_preset("paper-nominal")
    doc: dict[str, Any] = {"seeds": seeds, "validation_placements": n_val, "held_out_places": 6}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        vals = {s: held_out(truth, s, n_val) for s in seeds}
        trains: dict[tuple[str, int], Path] = {}
        for label, design in DESIGNS.items():
            for s in seeds if label.startswith("guided (") else seeds[:3]:
                out = folder / f"{len(trains)}"
                simulate_preset(out, seed=s, validation=0, held_out_places=0, **design)
                trains[(label, s)] = out / "train.jsonl"
        default = "guided (default)"
        doc["methods"] = {
            name: summarise(
                [run_case(trains[(default, s)], truth, nominal, vals[s], opts, s) for s in seeds]
            )
            for name, opts in METHODS.items()
        }
        doc["designs"] = {
            label: summarise(
                [
                    run_case(trains[(label, s)], truth, nominal, vals[s], FitOptions(), s)
                    for s in seeds[:3]
                ]
            )
            for label in DESIGNS
        }
        independent = []
        for s in seeds[:3]:
            arm = another_arm(s)
            gen = Independent(arm, 70_000 + s)
            path = folder / f"independent-{s}.jsonl"
            gen.write(path, 45, 4)
            val = gen.validation(n_val // 2)
            independent.append(run_case(path, arm, nominal, val, FitOptions(), s))
            independent[-1]["spsa_alone"] = run_case(
                path, arm, nominal, val, METHODS["spsa alone"], s
            )["ratio"]
        doc["independent"] = summarise(independent)
        doc["independent"]["spsa_alone_hole_ratio"] = [r["spsa_alone"]["hole"] for r in independent]
        nominal_path = folder / "0" / "nominal.json"
        repeat = 3 if args.quick else 5
        doc["command"] = command_time(
            trains[(default, seeds[0])], nominal_path, folder / "cal.json", repeat
        )
        doc["in_process_s"] = in_process_time(trains[(default, seeds[0])], nominal, repeat)
    print(json.dumps(doc, indent=1, default=float))
    if not args.json_only:
        print_tables(doc)
    return 0


def _row(name: str, r: dict[str, Any]) -> str:
    def span(key: str) -> str:
        return f"{r[key + '_median']:.3f} ({min(r[key]):.3f}–{max(r[key]):.3f})"

    return (
        f"{name:<34}{span('hole_ratio'):>24}{span('spat_max_ratio'):>24}"
        f"{span('spat_2s_ratio'):>24}{r['wall_s_median']:>9.3f}"
        f"{'yes' if r['all_converged'] else 'NO':>6}"
    )


def print_tables(doc: dict[str, Any]) -> None:
    head = (
        f"{'':<34}{'hole ratio':>24}{'articulation max ratio':>24}"
        f"{'articulation 2σ ratio':>24}{'wall s':>9}{'conv':>6}"
    )
    print(
        f"\nratios to the true arm on the same held-out readings: median (min–max); "
        f"{doc['validation_placements']} placements, {doc['held_out_places']} cone-seat places"
    )
    print(f"\ndefault design (guided), seeds {doc['seeds']}\n{head}")
    for name, r in doc["methods"].items():
        print(_row(name, r))
    r = doc["methods"]["default spsa+lm"]
    print(
        f"{'nominal (before calibrating)':<34}{r['nominal_hole_ratio_median']:>24.3f}"
        f"{r['nominal_spat_max_ratio_median']:>24.3f}"
    )
    print("default method, what each stage did (first seed): " + "; ".join(
        f"{s['method']} {s['before']:.4g} -> {s['after']:.4g} in {s['wall_s']:.3f} s"
        for s in r["stages_first_seed"]
    ))  # fmt: skip
    print(f"\ndesigns, default method, seeds {doc['seeds'][:3]}\n{head}")
    for name, r in doc["designs"].items():
        print(_row(name, r))
    ind = doc["independent"]
    print(f"\nindependent sessions (another arm, other noise and placements)\n{head}")
    print(_row("default spsa+lm", ind))
    print(
        "  spsa alone, hole ratio: " + ", ".join(f"{v:.3f}" for v in ind["spsa_alone_hole_ratio"])
    )
    print("  hz error (mm): " + ", ".join(f"{v:+.4f}" for v in ind["hz_error_mm"] if v is not None))
    print(f"  noise: {ind['noise_source']}")
    c = doc["command"]
    print("\nshortest of repeated runs (the machine may be shared; baselines from the same run)")
    for name, t in doc["in_process_s"].items():
        print(f"  in process, {name:<28}{t:>8.3f} s")
    print(
        f"  whole `idcmmd calibrate solve` command {c['command_s']:>8.3f} s; a bare interpreter "
        f"{c['python_startup_s']:.3f} s, importing the solver {c['import_solver_s']:.3f} s"
    )


if __name__ == "__main__":
    sys.exit(main())
