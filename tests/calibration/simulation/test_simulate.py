"""The simulator: placements, the virtual arm, session files, the paper preset and its CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from idcmm.calibration.files import read_calibration
from idcmm.calibration.fixture import Placement
from idcmm.calibration.ik import branch_of, gamma_from_readings, readings_from_gamma
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.planning.placements import (
    AZIMUTH_RANGE_DEG,
    RADIUS_RANGE_MM,
    plan_placements,
)
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import read_session
from idcmm.calibration.simulation.experiment import simulate_preset, write_session
from idcmm.calibration.simulation.virtual_arm import (
    PAPER_NOISE_DEG,
    VirtualArm,
    hole_distance_errors,
)
from idcmm.calibration.verify import spat_test
from idcmm.daemon.cli import main

D = 40.05


@pytest.fixture(scope="module")
def truth() -> KinematicModel:
    return load_preset("paper-true")


@pytest.fixture(scope="module")
def nominal() -> KinematicModel:
    return load_preset("paper-nominal")


def test_placements_lie_on_the_plates_in_the_workspace(truth: KinematicModel) -> None:
    rng = np.random.default_rng(1)
    pl = plan_placements(
        300, rng, heights_mm=(30.0, 80.0), wrist_flip="alternate", true_model=truth
    )
    assert len(pl) == 300
    holes = np.stack([p.holes_mm for p in pl])  # (300, 2, 3)
    np.testing.assert_allclose(np.linalg.norm(holes[:, 0] - holes[:, 1], axis=1), D, atol=1e-12)
    expected_z = np.where(np.arange(300) % 2 == 0, 30.0, 80.0)
    np.testing.assert_array_equal(holes[:, :, 2], np.column_stack((expected_z, expected_z)))
    assert [p.height_mm for p in pl[:4]] == [30.0, 80.0, 30.0, 80.0]
    assert [p.wrist_flipped for p in pl[:4]] == [False, True, False, True]
    r = np.hypot(holes[..., 0], holes[..., 1])
    az = np.degrees(np.arctan2(holes[..., 1], holes[..., 0]))
    assert r.min() >= RADIUS_RANGE_MM[0] - 1e-9 and r.max() <= RADIUS_RANGE_MM[1] + 1e-9
    # Both holes sit within the sector's angular range give or take the cuboid's half-length.
    slack = np.degrees(D / 2 / RADIUS_RANGE_MM[0])
    assert az.min() >= AZIMUTH_RANGE_DEG[0] - slack and az.max() <= AZIMUTH_RANGE_DEG[1] + slack
    # Yaw is the direction from hole 0 to hole 1.
    for p in pl[:20]:
        d = p.holes_mm[1] - p.holes_mm[0]
        assert np.degrees(np.arctan2(d[1], d[0])) % 360 == pytest.approx(p.yaw_deg % 360, abs=1e-9)
        np.testing.assert_array_equal(p.axis, [0.0, 0.0, -1.0])
    # Random orientations: the yaws cover the circle.
    assert np.histogram([p.yaw_deg for p in pl], bins=6, range=(0, 360))[0].min() > 20


def test_placements_depend_only_on_the_generator(truth: KinematicModel) -> None:
    a = plan_placements(20, np.random.default_rng(7), true_model=truth)
    b = plan_placements(20, np.random.default_rng(7), true_model=truth)
    c = plan_placements(20, np.random.default_rng(8), true_model=truth)
    assert all(np.array_equal(x.holes_mm, y.holes_mm) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0].holes_mm, c[0].holes_mm)


def test_placement_arguments_are_checked(truth: KinematicModel) -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="wrist_flip"):
        plan_placements(2, rng, wrist_flip="sometimes", true_model=truth)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="heights_mm"):
        plan_placements(2, rng, heights_mm=(), true_model=truth)
    with pytest.raises(ValueError, match="could not place"):
        plan_placements(2, rng, radius_mm=(1500.0, 1600.0), true_model=truth)


@pytest.mark.parametrize("flip", [False, True, "alternate"])
def test_true_model_puts_the_holes_exactly_d_apart_and_parallel(
    truth: KinematicModel, flip: bool | str
) -> None:
    pl = plan_placements(
        200, np.random.default_rng(2), heights_mm=(30.0, 80.0), wrist_flip=flip, true_model=truth
    )
    arm = VirtualArm(truth, noise_deg=0.5)  # a big noise that `noise=False` must leave out
    q0, q1 = arm.insert(pl, noise=False)
    assert np.all((q0 >= 0) & (q0 < 360) & (q1 >= 0) & (q1 < 360))
    p0, z0 = truth.tip_and_axis(q0)
    p1, z1 = truth.tip_and_axis(q1)
    assert np.max(np.abs(np.linalg.norm(p0 - p1, axis=1) - D)) < 1e-9
    assert np.max(np.abs(np.einsum("ij,ij->i", z0, z1) - 1.0)) < 1e-12
    assert np.max(np.linalg.norm(np.cross(z0, z1), axis=1)) < 1e-9
    holes = np.stack([p.holes_mm for p in pl])
    assert np.max(np.abs(p0 - holes[:, 0])) < 1e-9 and np.max(np.abs(p1 - holes[:, 1])) < 1e-9
    _, wrist = branch_of(gamma_from_readings(truth, q0))
    np.testing.assert_array_equal(wrist, [p.wrist_flipped for p in pl])


def test_noise_and_quantisation(truth: KinematicModel) -> None:
    pl = plan_placements(400, np.random.default_rng(3), true_model=truth)
    exact = VirtualArm(truth, noise_deg=0.0).insert(pl)[0]
    noisy = VirtualArm(truth, noise_deg=0.01, rng=np.random.default_rng(4)).insert(pl)[0]
    dev = noisy - exact
    assert abs(dev.std() - 0.01) < 0.001 and abs(dev.mean()) < 0.001
    cpr = (16384, 16384, 8192, 4096, 4096)
    q = VirtualArm(truth, noise_deg=0.0, counts_per_rev=cpr).insert(pl)[0]
    counts = q / 360.0 * np.array(cpr)
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    assert np.max(np.abs(q - exact)) <= 360.0 / 4096 / 2 + 1e-9
    with pytest.raises(ValueError, match="counts_per_rev"):
        VirtualArm(truth, counts_per_rev=(4096, 4096))
    with pytest.raises(ValueError, match="noise_deg"):
        VirtualArm(truth, noise_deg=-1.0)


def test_paper_noise_gives_the_papers_noise_floor(
    truth: KinematicModel, nominal: KinematicModel
) -> None:
    """≈0.004° per reading makes the true model miss D by ≈0.03 mm (the paper: 0.0297 ± 0.026)."""
    pl = plan_placements(2000, np.random.default_rng(10), true_model=truth)
    arm = VirtualArm(truth, noise_deg=PAPER_NOISE_DEG, rng=np.random.default_rng(11))
    q0, q1 = arm.insert(pl)
    err = hole_distance_errors(truth, q0, q1)
    assert 0.024 < err.mean() < 0.034 and 0.015 < err.std() < 0.03
    # The nominal model (Table 1 with the assumed a-values) misses by ≈0.2 mm.
    assert 0.15 < hole_distance_errors(nominal, q0, q1).mean() < 0.3


def test_articulations_keep_the_tip_on_one_point(truth: KinematicModel) -> None:
    arm = VirtualArm(truth, noise_deg=0.0)
    point = np.array([300.0, 50.0, 30.0])
    q = arm.articulations(point, 24, max_tilt_deg=40.0)
    tips, axes = truth.tip_and_axis(q)
    assert np.max(np.linalg.norm(tips - point, axis=1)) < 1e-9
    tilt = np.degrees(np.arccos(np.clip(-axes[:, 2], -1, 1)))
    assert tilt.max() <= 40.0 + 1e-6 and tilt.max() > 30.0
    # Different configurations: every joint moves, and both wrist postures occur.
    assert np.all(np.ptp(gamma_from_readings(truth, q)[:, :3], axis=0) > 1.0)
    _, wrist = branch_of(gamma_from_readings(truth, q))
    assert 0 < wrist.sum() < len(wrist)


def _placement(truth: KinematicModel, seed: int = 0) -> list[Placement]:
    return plan_placements(3, np.random.default_rng(seed), true_model=truth)


def test_write_session_round_trip(tmp_path: Path, truth: KinematicModel) -> None:
    pl = _placement(truth)
    arm = VirtualArm(truth, rng=np.random.default_rng(1))
    q0, q1 = arm.insert(pl)
    r0, r1 = arm.insert([pl[0]] * 4)
    path = tmp_path / "s.jsonl"
    write_session(path, pl, q0, q1, meta={"who": "test"}, repeats=(r0, r1), samples=40)
    s = read_session(path)
    assert s.header.meta["who"] == "test" and len(s.header.meta["placements"]) == 3
    assert s.header.fixture.hole_distance_mm == D
    g0, g1, locs = s.pairs()
    np.testing.assert_array_equal(locs, [0, 1, 2])
    np.testing.assert_allclose(g0, q0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(g1, q1, rtol=0, atol=1e-12)
    k0, k1 = s.repeat_pairs()
    np.testing.assert_allclose(k0, r0, atol=1e-12)
    np.testing.assert_allclose(k1, r1, atol=1e-12)
    s0, _ = s.pair_std()
    assert 0.002 < s0.mean() < 0.006  # spread of 40 samples jittering by 0.004°
    assert all(r.samples == 40 for r in s.insertions.values())
    with pytest.raises(FileExistsError):
        write_session(path, pl, q0, q1)
    with pytest.raises(ValueError, match=r"shape \(3, 5\)"):
        write_session(tmp_path / "t.jsonl", pl, q0[:2], q1)


def _strip_times(path: Path) -> list[dict]:
    out = []
    for line in path.read_text().splitlines():
        doc = json.loads(line)
        doc.pop("created", None)
        doc.pop("t", None)
        out.append(doc)
    return out


def test_simulate_preset_is_reproducible(tmp_path: Path) -> None:
    a = simulate_preset(tmp_path / "a", seed=5, locations=6, validation=3)
    b = simulate_preset(tmp_path / "b", seed=5, locations=6, validation=3)
    c = simulate_preset(tmp_path / "c", seed=6, locations=6, validation=3)
    for role in ("nominal", "truth"):
        assert a[role].read_bytes() == b[role].read_bytes()
    for role in ("train", "validate"):
        assert _strip_times(a[role]) == _strip_times(b[role])
        assert _strip_times(a[role]) != _strip_times(c[role])
    with pytest.raises(FileExistsError):
        simulate_preset(tmp_path / "a", seed=5, locations=6, validation=3)
    simulate_preset(tmp_path / "a", seed=6, locations=6, validation=3, overwrite=True)
    assert _strip_times(a["train"]) == _strip_times(c["train"])


def test_simulate_preset_contents(
    tmp_path: Path, truth: KinematicModel, nominal: KinematicModel
) -> None:
    paths = simulate_preset(tmp_path, seed=1)
    assert read_calibration(paths["truth"]).digest() == truth.digest()
    assert read_calibration(paths["nominal"]).digest() == nominal.digest()
    train, val = read_session(paths["train"]), read_session(paths["validate"])
    assert train.complete_locations() == list(range(45)) and not train.incomplete_locations()
    assert val.complete_locations(validation=True) == list(range(15))
    assert train.complete_locations(validation=True) == []
    r0, r1 = train.repeat_pairs()
    assert r0.shape == r1.shape == (16, 5)
    assert sorted({r.location for r in train.repeats}) == list(range(16))
    # The repeats are re-seatings of one placement: the true model sees one hole pair.
    p0, _ = truth.tip_and_axis(r0)
    fixed = np.array(train.header.meta["repeat_placement"]["holes_mm"])
    assert np.max(np.linalg.norm(p0 - fixed[0], axis=1)) < 0.2
    assert np.ptp(r0, axis=0).max() > 0  # but not identical readings
    q0, q1, _ = train.pairs()
    err = hole_distance_errors(truth, q0, q1)
    assert 0.005 < err.mean() < 0.08


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse refusing an argument
        rc = int(exc.code or 0)
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_cli_writes_four_loadable_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    rc, text, _ = _cli(["calibrate", "simulate", "--preset", "paper", "--out", str(out)], capsys)
    assert rc == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["nominal.json", "train.jsonl", "truth.json", "validate.jsonl"]
    for name in names:
        assert str(out / name) in text
    read_calibration(out / "nominal.json")
    read_calibration(out / "truth.json")
    read_session(out / "train.jsonl")
    read_session(out / "validate.jsonl")
    lines = [ln for ln in text.splitlines() if ln.startswith("validation |D")]
    assert len(lines) == 2 and "nominal" in lines[0] and "truth" in lines[1]
    # The printed figures are those of the files.
    val = read_session(out / "validate.jsonl")
    q0, q1, _ = val.pairs()
    truth = read_calibration(out / "truth.json")
    mean = hole_distance_errors(truth, q0, q1).mean()
    assert f"mean {mean:.4f} mm" in lines[1]
    # The default design is the guided calibration's: two heights, the wrist turned
    # over, 4 cone-seat places of 8 articulations to train on and 3 held out.
    train = read_session(out / "train.jsonl")
    assert train.header.meta["design"] == "guided"
    assert train.header.meta["heights_mm"] == [30.0, 80.0]
    assert train.header.meta["wrist_flip"] == "alternate"
    assert sorted({p for p, _ in train.spat}) == [0, 1, 2, 3] and len(train.spat) == 32
    assert sorted({p for p, _ in val.spat}) == [0, 1, 2] and len(val.spat) == 24
    spat = spat_test(truth, {p: q for p, (_, q) in val.spat_readings().items()})
    arts = [ln for ln in text.splitlines() if ln.startswith("validation articulation")]
    assert len(arts) == 2 and "truth" in arts[1]
    assert f"largest deviation {spat.max_mm:.4f} mm" in arts[1]
    # the true arm puts every articulation of a place on one point, within the noise
    assert spat.max_mm < 0.15


def test_cli_paper_design_has_no_cone_seat(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "paper"
    args = ["calibrate", "simulate", "--design", "paper", "--out", str(out), "--locations", "5"]
    rc, text, _ = _cli(args, capsys)
    assert rc == 0 and "articulation" not in text
    train = read_session(out / "train.jsonl")
    assert train.header.meta["heights_mm"] == [30.0] and train.header.meta["wrist_flip"] is False
    assert train.spat == {} and read_session(out / "validate.jsonl").spat == {}


def test_cli_options_and_refusals(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "x"
    args = ["calibrate", "simulate", "--out", str(out), "--locations", "4", "--validation", "2"]
    more = ["--seed", "3", "--noise-deg", "0", "--heights", "30,80", "--wrist-flip", "alternate"]
    rc, _, _ = _cli(args + more, capsys)
    assert rc == 0
    s = read_session(out / "train.jsonl")
    assert (
        s.header.meta["heights_mm"] == [30.0, 80.0] and s.header.meta["wrist_flip"] == "alternate"
    )
    q0, q1, _ = s.pairs()
    assert hole_distance_errors(read_calibration(out / "truth.json"), q0, q1).max() < 1e-9
    # A folder with files in it is refused unless --overwrite (or its old name --force),
    # and what is replaced is kept as NAME.bak.
    rc, _, err = _cli(args, capsys)
    assert rc == 2 and "--overwrite" in err
    rc, _, _ = _cli([*args, "--overwrite"], capsys)
    assert rc == 0 and (out / "train.jsonl.bak").is_file()
    rc, _, _ = _cli([*args, "--force"], capsys)
    assert rc == 0
    (tmp_path / "file").write_text("x")
    rc, _, err = _cli(["calibrate", "simulate", "--out", str(tmp_path / "file")], capsys)
    assert rc == 2 and "not a folder" in err
    for bad, word in (
        (["--heights", "thirty"], "--heights: expected comma-separated numbers of mm"),
        (["--heights", "30,nan"], "--heights: expected comma-separated numbers of mm"),
        (["--locations", "0"], ">= 1"),
        (["--noise-deg", "-1"], "noise"),
        (["--wrist-flip", "sometimes"], "invalid choice"),
        (["--preset", "other"], "invalid choice"),
    ):
        rc, _, err = _cli(["calibrate", "simulate", "--out", str(tmp_path / "y"), *bad], capsys)
        assert rc == 2 and word in err, (bad, err)
    assert not (tmp_path / "y").exists()


def test_readings_of_a_session_are_not_mistaken_for_angles(
    tmp_path: Path, truth: KinematicModel
) -> None:
    """The session holds sensor readings θ, not the true angles γ (they differ by Eq. 11)."""
    pl = _placement(truth, 4)
    arm = VirtualArm(truth, noise_deg=0.0)
    gamma = arm.solve_ik(pl[0].holes_mm, pl[0].axis)
    theta = arm.readings(gamma, noise=False)
    np.testing.assert_allclose(theta, readings_from_gamma(truth, gamma), atol=0)
    e = np.array([j.offset_deg for j in truth.joints])
    assert np.max(np.abs(np.mod(theta - gamma + 180, 360) - 180)) > 0.5 * np.abs(e).max()
