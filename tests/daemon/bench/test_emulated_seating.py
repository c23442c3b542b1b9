"""The emulated operator's seating: the step's own at every press, until the solve asks again."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from idcmm.calibration.fixture import Placement
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import RefusalRecord, Session, now, read_session
from idcmm.calibration.simulation.demo_arm import DemoArm
from idcmm.calibration.simulation.experiment import simulate_preset
from idcmm.calibration.simulation.operator import VirtualOperator
from idcmm.calibration.simulation.virtual_arm import PAPER_NOISE_DEG
from idcmm.daemon.bench.operators import SOLVE_RETAKE_REASON, EmulatedOperator, solve_round
from idcmm.daemon.bench.steps import Step, StepKind


def _setup(tmp_path: Path) -> tuple[EmulatedOperator, Step, Session]:
    model = load_preset("paper-nominal")
    p, z = model.tip_and_axis(np.array([[20.0, 60.0, -40.0, 20.0, 150.0]]))
    place = Placement(np.array([p[0], p[0] + [60.0, 0.0, 0.0]]), z[0], 0.0, float(p[0, 2]), False)
    op = EmulatedOperator(VirtualOperator(model), model, seed=3, home_gamma_deg=DemoArm.CENTER_DEG)
    paths = simulate_preset(
        tmp_path, design="guided", seed=2, locations=3, validation=0, places=0, held_out_places=0
    )
    return op, Step(4, StepKind.INSERTION, 2, 0, place), read_session(paths["train"])


def _refuse(session: Session, hole: int, reason: str) -> None:
    session.apply(RefusalRecord(kind="refusal", refused="insertion", location=2, hole=hole,
                                reason=reason, joint_deg=[0.0] * 5, t=now()))  # fmt: skip


def test_a_retake_after_the_solve_is_a_new_seating_drawn_reproducibly(tmp_path: Path) -> None:
    op, step, session = _setup(tmp_path)
    first = op.target(step)
    op.session = session
    assert np.array_equal(op.target(step, 3), first)  # any press of the step, before the solve
    _refuse(session, 0, "not seated: the holes come out +0.40 mm off — Insert again")
    _refuse(session, 1, f"{SOLVE_RETAKE_REASON} (4.1 σ): re-measured")  # the other hole's
    assert solve_round(session, step) == 0
    assert np.array_equal(op.target(step, 1), first)  # a prompt's re-take seats the same way
    _refuse(session, 0, f"{SOLVE_RETAKE_REASON} (4.1 σ): re-measured")
    assert solve_round(session, step) == 1
    again = op.target(step)
    moved = np.abs(again - first)
    # a new draw of the joints' seating error (sd PAPER_NOISE_DEG each) and of the ball's
    assert 0.0 < np.max(moved) < 6 * np.sqrt(2) * PAPER_NOISE_DEG + 0.01
    twin = EmulatedOperator(op.virtual, op.arm.model, seed=3, home_gamma_deg=DemoArm.CENTER_DEG)
    twin.session = session
    assert np.array_equal(twin.target(step), again)  # a resume draws it again
    _refuse(session, 0, f"{SOLVE_RETAKE_REASON} (3.2 σ): re-measured")
    third = op.target(step)
    assert not np.array_equal(third, again) and not np.array_equal(third, first)
