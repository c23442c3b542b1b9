"""``--plot`` after the README's plain ``pip install .``: matplotlib is the ``plot`` extra.

The test environment has matplotlib (the ``test`` extra), so the child process hides it the
way a plain install lacks it: ``sys.modules["matplotlib"] = None`` makes every import of it
fail with ImportError. Each command refuses in one line, naming the install that fixes it,
before anything starts.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

WITHOUT_MATPLOTLIB = (
    "import sys; sys.modules['matplotlib'] = None; "
    "from idcmm.daemon.cli import main; sys.exit(main(sys.argv[1:]))"
)


@pytest.mark.parametrize(
    "argv",
    [
        ["verify", "--emulate", "--yes", "--mpe-length", "0.2", "--mpe-spat", "0.5"],
        ["calibrate", "solve", "train.jsonl", "--nominal", "nominal.json", "--out", "cal.json"],
    ],
    ids=["verify", "calibrate-solve"],
)
def test_plot_without_matplotlib_names_the_extra(tmp_path: Path, argv: list[str]):
    r = subprocess.run(
        [sys.executable, "-c", WITHOUT_MATPLOTLIB, *argv, "--plot", str(tmp_path / "p.png")],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "needs matplotlib" in lines[0] and "pip install '.[plot]'" in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing made, nothing started
