"""Joint sources for the emulator: the wandering DemoArm and the obedient VirtualOperator."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from idcmm.calibration.model import KinematicModel
from idcmm.calibration.planning.placements import plan_placements
from idcmm.calibration.presets import load_preset
from idcmm.calibration.simulation.demo_arm import DemoArm
from idcmm.calibration.simulation.operator import PRESS_MIN_SAMPLES, VirtualOperator


@pytest.fixture(scope="module")
def truth() -> KinematicModel:
    return load_preset("paper-true")


def _run(source, t0: float, t1: float, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ts = np.arange(t0, t1, dt)
    out = [source.sample(float(t)) for t in ts]
    q = np.array([o[0] for o in out])
    b = np.array([o[1] for o in out])
    return ts, q, b


def _edges(b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.diff((b & 1).astype(int))
    return np.nonzero(d == 1)[0] + 1, np.nonzero(d == -1)[0] + 1


def test_demo_arm_wanders_pauses_and_presses(truth: KinematicModel) -> None:
    arm = DemoArm(truth, seed=3)
    ts, q, b = _run(arm, 0.0, 30.0, 0.005)
    assert np.all((q >= 0) & (q < 360))
    assert set(np.unique(b)) == {0, 1}
    rise, fall = _edges(b)
    # One press per cycle, press_at_s into each pause, lasting press_s.
    np.testing.assert_allclose(ts[rise], 6.0 * np.arange(5) + 4.0 + 0.8, atol=0.006)
    np.testing.assert_allclose(ts[fall] - ts[rise], 0.15, atol=0.006)
    tips, axes = truth.tip_and_axis(q)
    assert np.all(axes[:, 2] < -0.7)  # stylus pointing down
    assert tips[:, 2].min() > 0 and tips[:, 2].max() < 250
    # No jumps: 5 ms apart the tip moves far less than a millimetre.
    assert np.max(np.linalg.norm(np.diff(tips, axis=0), axis=1)) < 1.0
    for r in rise:
        still = (ts >= ts[r] - 0.7) & (ts <= ts[r] + 0.5)  # inside the pause [4, 6) s of its cycle
        assert np.max(np.std(tips[still], axis=0)) < 0.05  # jitter of 0.004° only
    # Between pauses it travels.
    pause_tips = np.array([tips[r] for r in rise])
    assert np.min(np.linalg.norm(np.diff(pause_tips, axis=0), axis=1)) > 5.0
    assert np.ptp(tips[:, 0]) > 50 and np.ptp(tips[:, 1]) > 50


def test_demo_arm_noise_free_pause_is_exactly_still(truth: KinematicModel) -> None:
    arm = DemoArm(truth, seed=1, noise_deg=0.0, move_s=1.0, hold_s=0.5, press_at_s=0.2)
    ts, q, b = _run(arm, 0.0, 3.0, 0.001)
    moving = np.any(np.diff(q, axis=0) != 0, axis=1)
    still = ~moving
    # Each 1.5 s cycle stands still for its 0.5 s pause: 1 s in two cycles (±ease-in/out).
    assert still.sum() * 0.001 == pytest.approx(2 * 0.5, abs=0.08)
    assert all(arm.holding(float(t)) for t in ts[b == 1])
    assert arm.gamma(0.0) != DemoArm(truth, seed=2, noise_deg=0.0).gamma(0.0)
    twin = DemoArm(truth, seed=1, noise_deg=0.0, move_s=1.0, hold_s=0.5, press_at_s=0.1)
    assert arm.gamma(7.3) == twin.gamma(7.3)
    with pytest.raises(ValueError, match="pedal press"):
        DemoArm(truth, hold_s=0.5, press_at_s=0.45, press_s=0.15)


def _operator(truth: KinematicModel, **kw) -> VirtualOperator:
    base = {"move_s": 0.05, "settle_s": 0.02, "hold_s": 0.1, "press_s": 0.03}
    return VirtualOperator(truth, **{**base, **kw})


def test_operator_inserts_into_the_holes_and_presses(truth: KinematicModel) -> None:
    placement = plan_placements(1, np.random.default_rng(4), true_model=truth)[0]
    op = _operator(truth, seed=1, noise_deg=0.0, jitter_deg=0.0)
    t0 = time.monotonic()
    op.insert(placement, 0)
    op.insert(placement, 1, press=0x02)
    assert not op.idle()
    _, q, b = _run(op, t0, t0 + 1.0, 0.001)
    tips, axes = truth.tip_and_axis(q)
    rise0 = np.nonzero(b == 0x01)[0]
    rise1 = np.nonzero(b == 0x02)[0]
    assert rise0.size and rise1.size and rise0[-1] < rise1[0]
    # While a pedal is down the stylus sits exactly in its hole, along the hole axis.
    assert np.max(np.linalg.norm(tips[rise0] - placement.holes_mm[0], axis=1)) < 1e-9
    assert np.max(np.linalg.norm(tips[rise1] - placement.holes_mm[1], axis=1)) < 1e-9
    assert np.max(np.abs(axes[rise1] - placement.axis)) < 1e-9
    # It held still for settle + hold before pressing: 0.12 s of identical readings.
    first = rise0[0]
    window = q[first - 110 : first + 1]
    assert np.all(window == window[-1])
    # Press and release: 30 ms each, then a still moment.
    assert rise0.size == pytest.approx(30, abs=2)
    assert op.wait_idle(2.0) and op.idle()


def test_a_press_no_sample_saw_is_seen_late(truth: KinematicModel) -> None:
    """A starved emulator thread that samples only before and after the press window still
    sees the press (late) in PRESS_MIN_SAMPLES samples, then the release: never a press
    lost for good, nor in one packet only (the host may refuse the packet after a stall)."""
    op = _operator(truth, seed=1, noise_deg=0.0, jitter_deg=0.0)
    t0 = time.monotonic()
    op.go_to(DemoArm.CENTER_DEG)
    press_t0 = t0 + 0.05 + 0.02 + 0.1  # move, settle, hold
    assert op.gamma_and_buttons(press_t0 - 0.01)[1] == 0  # still holding, before the press
    late = [op.gamma_and_buttons(press_t0 + 0.5 + 0.001 * k) for k in range(5)]
    assert [b for _, b in late] == [0x01] * PRESS_MIN_SAMPLES + [0] * (5 - PRESS_MIN_SAMPLES)
    assert late[0][0] == pytest.approx(DemoArm.CENTER_DEG, abs=1e-9)
    # a press sampled often enough in its window is not repeated later
    op.go_to(DemoArm.CENTER_DEG)
    press, release = op._plan[-2], op._plan[-1]
    for k in range(PRESS_MIN_SAMPLES):
        assert op.gamma_and_buttons(press.t0 + 0.001 * (k + 1))[1] == 0x01
    assert op.gamma_and_buttons(release.t1 + 1.0)[1] == 0


def test_operator_seating_noise_and_jitter(truth: KinematicModel) -> None:
    placement = plan_placements(1, np.random.default_rng(5), true_model=truth)[0]
    misses = []
    for seed in range(8):
        op = _operator(truth, seed=seed, noise_deg=0.004, jitter_deg=0.0)
        t0 = time.monotonic()
        op.insert(placement, 0)
        _, q, b = _run(op, t0, t0 + 0.4, 0.002)
        tips, _ = truth.tip_and_axis(q[b == 1])
        assert np.ptp(tips, axis=0).max() == 0.0  # no jitter: one seated pose
        misses.append(np.linalg.norm(tips[0] - placement.holes_mm[0]))
    # 0.004° per joint moves the tip by some hundredths of a millimetre, never zero.
    assert min(misses) > 0.0 and max(misses) < 0.3
    op = _operator(truth, seed=9, noise_deg=0.0, jitter_deg=0.01)
    t0 = time.monotonic()
    op.go_to([30.0, 45.0, -30.0, 20.0, 150.0])
    _, q, b = _run(op, t0 + 0.08, t0 + 0.17, 0.001)  # still, before the press
    spread = q.std(axis=0)
    assert np.all((spread > 0.007) & (spread < 0.013))


def test_operator_moves_freely_without_pressing(truth: KinematicModel) -> None:
    op = _operator(truth, seed=2)
    t0 = time.monotonic()
    op.move_freely(0.6)
    ts, q, b = _run(op, t0, t0 + 0.6, 0.005)
    assert not b.any()
    tips, _ = truth.tip_and_axis(q)
    speed = np.linalg.norm(np.diff(tips, axis=0), axis=1) / 0.005
    inner = (ts[1:] > t0 + 0.1) & (ts[1:] < t0 + 0.5)
    assert np.median(speed[inner]) > 20.0  # mm/s: never still in the middle of it
    assert op.wait_idle(2.0)
    # Afterwards it rests where it began.
    end = op.sample(time.monotonic())[0]
    np.testing.assert_allclose(end, q[0], atol=0.05)


def test_operator_refuses_bad_commands_and_samples_from_threads(truth: KinematicModel) -> None:
    op = _operator(truth, seed=3)
    placement = plan_placements(1, np.random.default_rng(6), true_model=truth)[0]
    with pytest.raises(ValueError, match="5 finite"):
        op.go_to([1.0, 2.0])
    with pytest.raises(ValueError, match="hole"):
        op.insert(placement, 2)
    with pytest.raises(ValueError, match="seconds"):
        op.move_freely(0.0)
    errors: list[BaseException] = []
    stop = threading.Event()

    def sampler() -> None:
        try:
            while not stop.is_set():
                q, _ = op.sample(time.monotonic())
                assert len(q) == 5 and all(0 <= x < 360 for x in q)
        except BaseException as exc:  # reported below
            errors.append(exc)

    thread = threading.Thread(target=sampler)
    thread.start()
    for hole in (0, 1, 0, 1):
        op.insert(placement, hole, press=None)
    op.move_freely(0.1)
    assert op.wait_idle(3.0)
    stop.set()
    thread.join(2.0)
    assert not thread.is_alive() and not errors


def test_operator_turns_each_joint_the_short_way_round(truth: KinematicModel) -> None:
    home = (35.0, 50.0, -30.0, 170.0, 160.0)
    op = _operator(truth, seed=4, noise_deg=0.0, jitter_deg=0.0, home_gamma_deg=home)
    t0 = time.monotonic()
    op.go_to([35.0, 50.0, -30.0, -175.0, -170.0], press=None)  # 15° and 30° away, across ±180
    path = np.array([op.gamma_and_buttons(t0 + k * 0.001)[0] for k in range(200)])
    assert np.max(np.abs(np.diff(path, axis=0))) < 1.5  # no 330° swing, no jump
    np.testing.assert_allclose(np.mod(path[-1], 360), np.mod([35, 50, -30, -175, -170], 360))
