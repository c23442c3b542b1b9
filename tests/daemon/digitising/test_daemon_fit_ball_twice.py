"""A ball compensated twice: ``capture --ball-radius`` moves the points and says so in the
file's header; ``fit --ball-radius`` on such a file warns (and still fits as told).

The points are ball centres 11.5 mm from the centre of a 10 mm sphere, the stylus pointing
at that centre (normal to the surface), captured from a test-played daemon through the real
``idcmmd capture``. By hand: the contact points lie on the 10 mm sphere, so fitting them
gives 10 mm; taking a 1.5 mm ball off those again gives 8.5 mm.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from daemon_helpers import FakeDaemon, endpoint, idcmmd

ARM = f"ball{os.getpid()}"
DIGEST = "0123456789abcdef"
CENTRE = np.array([120.0, -40.0, 75.0])
DIRS = np.array(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [1, 1, 1], [-1, 1, 1], [1, -1, 1]],
    dtype=float,
)
DIRS /= np.linalg.norm(DIRS, axis=1, keepdims=True)
BALL_CENTRES = CENTRE + 11.5 * DIRS  # a 1.5 mm ball touching a 10 mm sphere


def _capture(tmp_path: Path, name: str, *extra: str) -> Path:
    d = FakeDaemon(ARM, DIGEST)
    out = tmp_path / name
    try:
        child = idcmmd("capture", "--arm", ARM, "--connect", endpoint(d.port), "--out", str(out),
                       "--count", str(len(DIRS)), *extra)  # fmt: skip
        d.wait_subscriber(d.point)
        for i, (tip, axis) in enumerate(zip(BALL_CENTRES, -DIRS, strict=True), start=1):
            msg = {
                "seq": i,
                "t_ns": 1_700_000_000_000_000_000 + i,
                "pedal": "right",
                "button": 0,
                "tip_mm": list(tip),
                "std_mm": [0.01, 0.01, 0.01],
                "axis": list(axis),
                "n": 50,
                "window_s": 0.25,
                "calibration": DIGEST,
            }
            d.point.put(json.dumps(msg))
        assert child.wait(20) == 0, child.stderr
    finally:
        d.close()
    return out


def _fit(path: Path, *extra: str) -> tuple[float, str]:
    child = idcmmd("fit", "sphere", str(path), "--json", *extra)
    assert child.wait(30) == 0, child.stderr
    return json.loads(child.stdout)["radius_mm"], child.stderr


@pytest.fixture(scope="module")
def moved(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _capture(tmp_path_factory.mktemp("ball"), "moved.csv", "--ball-radius", "1.5")


def test_a_file_moved_by_capture_fits_its_contact_surface(moved: Path):
    radius, err = _fit(moved)
    assert radius == pytest.approx(10.0, abs=1e-3) and not err.strip()


def test_compensating_it_again_warns_and_names_both(moved: Path):
    radius, err = _fit(moved, "--ball-radius", "1.5")
    assert radius == pytest.approx(8.5, abs=1e-3)  # what was asked, twice compensated
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "warning" in lines[0] and str(moved) in lines[0]
    assert "already moved 1.5 mm" in lines[0] and "a second time" in lines[0]


def test_centres_compensated_once_do_not_warn(tmp_path: Path):
    centres = _capture(tmp_path, "centres.csv")
    radius, err = _fit(centres, "--ball-radius", "1.5")
    assert radius == pytest.approx(10.0, abs=1e-3) and not err.strip()
