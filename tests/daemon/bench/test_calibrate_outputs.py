"""Never lose bench work (issue 12 item 5): bad output paths are refused before anything starts,
in one line and exit status 2; a failure after the collection names the session and the exact
command that finishes the job, and that command works."""

from __future__ import annotations

import contextlib
import io
import shlex
import shutil
import sys
from pathlib import Path

import pytest

from idcmm.calibration.files import read_calibration, write_calibration
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import read_session
from idcmm.daemon.bench.install import emulated_install_path
from idcmm.daemon.bench.operators import EmulatedOperator
from idcmm.daemon.bench.steps import Step
from idcmm.daemon.cli import main

# 10 training locations: holes only, 8 leave d2 unseen and the solve refuses the design
HOLES = ["--repeats", "2", "--locations", "10", "--validation", "2", "--no-articulation"]


def cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(argv))
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def simulated(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("sim")
    rc, _, err = cli(
        "calibrate", "simulate", "--out", str(folder), "--locations", "12", "--validation", "0"
    )
    assert rc == 0, err
    return {"session": folder / "train.jsonl", "nominal": folder / "nominal.json"}


def refused(argv: list[str], *needles: str) -> str:
    rc, out, err = cli(*argv)
    assert rc == 2, (rc, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err  # one line, no traceback
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def test_calibrate_refuses_bad_out_and_session_paths_before_connecting(tmp_path):
    missing = tmp_path / "no-such-folder"
    session = tmp_path / "s.jsonl"
    emulated = ["calibrate", "--emulate", "--yes", *HOLES]
    refused([*emulated, "--session", str(session), "--out", str(missing / "c.json")],
            "--out", "does not exist")  # fmt: skip
    refused([*emulated, "--session", str(session), "--out", str(tmp_path)], "--out", "folder")
    refused([*emulated, "--session", str(missing / "s.jsonl")], "--session", "does not exist")
    assert not session.exists()  # nothing started
    refused([*emulated, "--resume", str(missing / "s.jsonl")], "--resume", "no such session")
    refused(["calibrate", "--emulate", "--yes", "--install", "--install-to", str(tmp_path)],
            "--install", "is a folder")  # fmt: skip
    assert not session.exists()


def test_solve_refuses_bad_out_and_plot_before_solving(simulated, tmp_path):
    base = ["calibrate", "solve", str(simulated["session"]), "--nominal", str(simulated["nominal"])]
    out = tmp_path / "cal.json"
    refused([*base, "--out", str(tmp_path / "nope" / "cal.json")], "--out", "does not exist")
    refused([*base, "--out", str(out), "--plot", str(tmp_path / "nope" / "p.png")], "--plot")
    refused([*base, "--out", str(out), "--plot", str(tmp_path / "p.xyz")], "--plot", ".png")
    refused([*base, "--out", str(out), "--plot", str(tmp_path)], "--plot", "folder")
    assert not out.exists()


def test_a_missing_plotting_library_is_refused_before_solving(simulated, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib raises ImportError
    base = ["calibrate", "solve", str(simulated["session"]), "--nominal", str(simulated["nominal"])]
    out = tmp_path / "cal.json"
    refused([*base, "--out", str(out), "--plot", str(tmp_path / "p.png")], "needs matplotlib")
    assert not out.exists()
    refused(["verify", "--emulate", "--yes", "--plot", str(tmp_path / "p.png")], "needs matplotlib")


def test_verify_refuses_a_bad_plot_before_collecting(tmp_path):
    session = tmp_path / "v.jsonl"
    argv = ["verify", "--emulate", "--yes", "--session", str(session)]
    refused([*argv, "--plot", str(tmp_path / "nope" / "p.png")], "--plot", "does not exist")
    refused([*argv, "--plot", str(tmp_path / "p.txt")], "--plot", ".png")
    assert not session.exists()


class RemoveOutFolder:
    """Emulated operator that, taking the last step, removes the folder --out points into
    (a disk unmounted, a folder cleaned up meanwhile)."""

    folder: Path
    last: int

    def __init__(self, inner: EmulatedOperator) -> None:
        self.inner = inner

    def go_home(self) -> None:
        self.inner.go_home()

    def perform(self, step: Step, attempt: int) -> None:
        if step.index == self.last and self.folder.exists():
            shutil.rmtree(self.folder)
        self.inner.perform(step, attempt)


def test_a_failure_after_collection_names_the_session_and_the_command_that_finishes(
    tmp_path, monkeypatch
):
    from idcmm.daemon.commands import calibrate

    session = tmp_path / "s.jsonl"
    out_folder = tmp_path / "results"
    out_folder.mkdir()
    RemoveOutFolder.folder, RemoveOutFolder.last = out_folder, 2 * (2 + 12) - 1
    real_run = calibrate.run

    def with_hook(args):
        return real_run(args, wrap=RemoveOutFolder)

    monkeypatch.setattr(calibrate, "run", with_hook)
    out = out_folder / "cal.json"
    rc, _, err = cli(
        "calibrate", "--emulate", "--yes", *HOLES, "--session", str(session), "--out", str(out)
    )
    assert rc == 1, err
    assert "Traceback" not in err
    assert f"the session {session} is complete" in err
    assert not out_folder.exists()
    s = read_session(session)
    assert len(s.complete_locations()) == 12 and len(s.repeats) == 4  # nothing lost
    command = err.strip().splitlines()[-1].split("finish with: ", 1)[1]
    argv = shlex.split(command)
    assert argv[:4] == ["idcmmd", "calibrate", "solve", str(session)]
    assert argv[argv.index("--out") + 1] == str(out)
    nominal = Path(argv[argv.index("--nominal") + 1])
    start = read_calibration(nominal).digest()
    assert start == s.header.meta["nominal_digest"]  # the model the session started from
    out_folder.mkdir()
    rc, _, err = cli(*argv[1:])
    assert rc == 0, err
    assert out.exists() and read_calibration(out).digest() != start


def test_verify_takes_the_installed_calibration_and_says_when_it_demonstrates(tmp_path):
    installed = emulated_install_path()
    small = ["--locations", "2", "--places", "1", "--articulations", "3", "--json"]
    try:
        installed.unlink(missing_ok=True)
        rc, _, err = cli("verify", "--emulate", "--yes", "--test", "spat", *small)
        assert rc == 0, err
        assert "verifying a demonstration calibration" in err
        installed.parent.mkdir(parents=True, exist_ok=True)
        write_calibration(load_preset("paper-true"), installed)
        rc, out, err = cli("verify", "--emulate", "--yes", "--test", "spat", *small)
        assert rc == 0, err
        assert f"calibration: the installed one, {installed}" in err
        assert "demonstration" not in err
        import json

        doc = json.loads(out)
        # the installed model *is* the true arm here: the same figures on the same readings
        spat = doc["spat"]
        assert spat["calibrated"]["max_mm"] == pytest.approx(spat["true arm"]["max_mm"], abs=1e-9)
        assert spat["nominal"]["max_mm"] > 5 * spat["true arm"]["max_mm"]
    finally:
        installed.unlink(missing_ok=True)
