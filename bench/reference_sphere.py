"""A certified reference sphere measured end to end on the emulator, as an operator checks an arm.

An emulated arm (the paper's true arm in its joints, on a pseudo-terminal)
whose virtual operator touches a sphere of diameter ``--diameter`` with a ball
stylus of radius ``--ball`` at ``--points`` places over its upper half, the
stylus normal to the surface, each seating off by the paper's reading noise;
``idcmmd run`` publishes the pedal points, ``idcmmd capture`` writes them and
``idcmmd fit sphere --ball-radius`` fits them. Done once with the true
calibration (what a perfect calibration reaches: noise and the encoders'
quantisation only) and once with the nominal one (what the sphere shows of an
uncalibrated arm). Figures: diameter error, centre error, form error, RMS,
and the wall time of the whole chain. Prints JSON, then a table.

    python bench/reference_sphere.py [--points 20] [--diameter 25.4] [--ball 1.0] [--seed 3]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from _common import figure_table

from idcmm.calibration.presets import load_preset
from idcmm.calibration.simulation.virtual_arm import PAPER_NOISE_DEG
from idcmm.daemon.bench.arms import emulated_arm
from idcmm.daemon.bench.operators import MAIN_PEDAL

#: Where the sphere sits: on the plate (30 mm), in front of the arm, left of straight ahead.
CENTRE_XY_MM = (320.0, 80.0)
PLATE_MM = 30.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def idcmmd(*args: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "idcmm.daemon", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def directions(n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` unit normals over the sphere's upper part (up to 70° from the top)."""
    polar = np.radians(np.concatenate(([0.0], rng.uniform(20.0, 70.0, n - 1))))
    azimuth = np.radians(rng.uniform(0.0, 360.0, n))
    return np.column_stack(
        (np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar))
    )


def seatings(arm: Any, centre: np.ndarray, reach_mm: float, normals: np.ndarray) -> list:
    """Joint angles seating the ball at each reachable normal, the stylus into the sphere."""
    out = []
    for n in normals:
        for flipped in (False, True):
            try:
                out.append(arm.solve_ik(centre + reach_mm * n, -n, wrist_flipped=flipped)[0])
                break
            except ValueError:
                continue
    return out


def wait_connected(endpoint: str, arm: str, timeout: float = 30.0) -> None:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    deadline = time.monotonic() + timeout
    with zenoh.open(conf) as s:
        while time.monotonic() < deadline:
            for reply in s.get(f"idcmm/{arm}/status", timeout=1.0):
                if reply.ok and json.loads(reply.ok.payload.to_bytes())["state"] == "connected":
                    return
            time.sleep(0.2)
    raise RuntimeError(f"the daemon for {arm} did not connect within {timeout} s")


def measure(cal: str, args: argparse.Namespace, folder: Path) -> dict:
    true = load_preset("paper-true")
    radius = args.diameter / 2.0
    centre = np.array([*CENTRE_XY_MM, PLATE_MM + radius])
    rng = np.random.default_rng(args.seed)
    normals = directions(4 * args.points, rng)
    out = folder / f"sphere-{cal.removeprefix('preset:')}.csv"
    port, arm = free_port(), f"sphere{os.getpid()}"
    endpoint = f"tcp/127.0.0.1:{port}"
    t0 = time.monotonic()
    with emulated_arm(true, load_preset("paper-nominal"), seed=args.seed, hold_s=0.8,
                      press_s=0.1, settle_s=0.1) as (path, operator):  # fmt: skip
        poses = seatings(operator.arm, centre, radius + args.ball, normals)[: args.points]
        if len(poses) < args.points:
            raise RuntimeError(f"only {len(poses)} of {args.points} places on the sphere reachable")
        run = idcmmd("run", "--port", path, "--calibration", cal, "--listen", endpoint,
                     "--arm", arm)  # fmt: skip
        cap = None
        try:
            wait_connected(endpoint, arm)
            cap = idcmmd("capture", "--arm", arm, "--connect", endpoint, "--out", str(out),
                         "--count", str(args.points))  # fmt: skip
            assert cap.stdout is not None
            cap.stdout.readline()  # "capturing points …": subscribed
            for k, gamma in enumerate(poses):
                seated = gamma + np.random.default_rng((args.seed, k)).normal(
                    0.0, PAPER_NOISE_DEG, 5
                )
                operator.go_to(seated, press=MAIN_PEDAL)
                operator.virtual.wait_idle()
                time.sleep(0.4)  # the daemon's point window closes before the next move
            try:
                cap.wait(30)
            except subprocess.TimeoutExpired:
                cap.terminate()
                got, _ = cap.communicate(timeout=10)
                run.terminate()
                _, log = run.communicate(timeout=10)
                raise RuntimeError(
                    f"capture did not get {args.points} points:\n{got}\n{log[-2000:]}"
                ) from None
        finally:
            for child in (cap, run):  # never leave a child behind, whatever went wrong
                if child is not None and child.poll() is None:
                    child.terminate()
                    child.wait(10)
    fit = subprocess.run(
        [sys.executable, "-m", "idcmm.daemon", "fit", "sphere", str(out), "--ball-radius",
         str(args.ball), "--json"],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    doc = json.loads(fit.stdout)
    return {
        "calibration": cal,
        "points": doc["n"],
        "diameter_mm": doc["diameter_mm"],
        "diameter_error_mm": doc["diameter_mm"] - args.diameter,
        "diameter_uncertainty_mm": doc["uncertainty"]["diameter_mm"],
        "centre_error_mm": float(np.linalg.norm(np.array(doc["centre_mm"]) - centre)),
        "form_mm": doc["form_mm"],
        "rms_mm": doc["rms_mm"],
        "wall_s": time.monotonic() - t0,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=20, help="points on the sphere (20)")
    parser.add_argument("--diameter", type=float, default=25.4, help="sphere diameter mm (25.4)")
    parser.add_argument("--ball", type=float, default=1.0, help="stylus ball radius mm (1.0)")
    parser.add_argument("--seed", type=int, default=3, help="seed of the places and the noise")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="idcmm-sphere-") as tmp:
        results = [measure(cal, args, Path(tmp)) for cal in ("preset:paper-true",
                                                             "preset:paper-nominal")]  # fmt: skip
    print(json.dumps({"diameter_mm": args.diameter, "ball_mm": args.ball, "runs": results},
                     indent=2))  # fmt: skip
    rows = []
    for r in results:
        name = r["calibration"].removeprefix("preset:")
        rows += [
            (f"{name}: diameter error", f"{r['diameter_error_mm']:+.4f} mm "
             f"(± {r['diameter_uncertainty_mm']:.4f})", "0 within the uncertainty"),
            (f"{name}: centre error", f"{r['centre_error_mm']:.4f} mm", "—"),
            (f"{name}: form error", f"{r['form_mm']:.4f} mm", "—"),
            (f"{name}: chain wall time", f"{r['wall_s']:.1f} s", "—"),
        ]  # fmt: skip
    print(figure_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
