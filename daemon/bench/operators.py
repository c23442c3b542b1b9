"""Who carries out a bench flow's prompts: a person, or the emulator's virtual operator.

A person needs only the prompt (:class:`HumanOperator`). With ``--emulate``
an :class:`EmulatedOperator` moves the emulator's virtual arm to where the
prompt says and presses its virtual pedal; the readings then come back over
the real pseudo-terminal protocol exactly as from hardware. Each seating is
drawn from a generator seeded with ``(seed, step)`` — never the clock, never
the attempt — so an emulated session is reproducible record for record, a
retake after "hold still" seats the same way, and a session resumed after a
kill records what the uninterrupted one would have. A re-take after the
solve is a new seating (the stylus was taken out, minutes passed): it is
drawn from ``(seed, step, round)``, ``round`` counting the step's re-takes
after the solve as the session records them (:func:`solve_round`), so it too
is reproducible and a resume draws it again.

A seating misses in two physical ways: the ball sits a few µm from the
hole's (or cone's) centre (:data:`SEATING_MM`, a scatter in space), and each
joint reads a little off (:data:`~idcmm.calibration.simulation.virtual_arm.PAPER_NOISE_DEG`).
Repeats of one hole therefore measure something, as at a real bench.

:class:`MistakeOperator` (``--emulate-mistakes N``) wraps it and makes the
mistakes a person makes, at ``N`` prompts drawn from the seed, cycling
through the kinds of :class:`MistakeKind`: the stylus in the wrong hole, an
insertion not fully seated (0.3–0.5 mm along the cuboid's hole line, the
direction its hole distance sees), the ball lifted out of the cone seat
(0.3–0.5 mm up) and the pedal pressed twice (the step recorded where the one
before was). A hole mistake is made at the second hole of a pair (or a
repeat after the first), where the pair check can tell which insertion is
wrong; a lifted ball at an articulation after a place's first; a double
press at a pair's second hole or at an articulation whose posture differs
from the one before (:data:`DOUBLE_PRESS_DEG`). A flow without such steps
gets the next kind that fits (``probe pivot``: lifted balls and double
presses only).
Each mistake is made once, at the first press of its step; the retake is
the step's ordinary seating, so a flow that catches every mistake records
what it would have without them.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from idcmm.calibration.model import KinematicModel
from idcmm.calibration.session import Session
from idcmm.calibration.simulation.operator import VirtualOperator
from idcmm.calibration.simulation.virtual_arm import PAPER_NOISE_DEG, VirtualArm
from idcmm.daemon.bench.steps import SpatStep, Step, StepKind

MAIN_PEDAL = 0x01
UNDO_PEDAL = 0x02

#: Standard deviation of where the ball comes to rest in a hole or the cone, per axis (mm).
SEATING_MM = 0.003
#: Size of a planted mis-seat and of a lifted ball (mm, uniform).
MISTAKE_MM = (0.3, 0.5)
#: A double press is planted only where the posture before differs by this much (degrees).
DOUBLE_PRESS_DEG = 30.0
#: How the reason of a refusal the solve asked for (a record it left out, re-measured) starts.
SOLVE_RETAKE_REASON = "the solve left it out of the fit"


class Operator(Protocol):
    """Who carries out the prompts."""

    def perform(self, step: Step, attempt: int) -> None:
        """Carry out ``step`` (the prompt has been shown); ``attempt`` counts retakes from 0."""

    def go_home(self) -> None:
        """Return the arm to its home rest (between repeats)."""


class HumanOperator:
    """A technician at the arm: reading the prompt is all it takes."""

    def perform(self, step: Step, attempt: int) -> None:
        return None

    def go_home(self) -> None:
        return None


class EmulatedOperator:
    """Drives a :class:`VirtualOperator` so that it does what each prompt says.

    ``seating_deg`` is the standard deviation of each joint's reading error
    per seating, ``seating_mm`` that of where the ball rests (per axis); both
    drawn per step from ``(seed, index)``, and from ``(seed, index, round)``
    for a re-take after the solve once :attr:`session` is set (see the module
    docstring).
    """

    def __init__(
        self,
        virtual: VirtualOperator,
        true_model: KinematicModel,
        *,
        seed: int,
        home_gamma_deg: Sequence[float],
        seating_deg: float = PAPER_NOISE_DEG,
        seating_mm: float = SEATING_MM,
    ) -> None:
        self.virtual = virtual
        self.arm = VirtualArm(true_model, noise_deg=0.0)
        self.seed = int(seed)
        self.seating_deg = float(seating_deg)
        self.seating_mm = float(seating_mm)
        self.home_gamma = np.array(home_gamma_deg, dtype=np.float64)
        self.pose = self.home_gamma.copy()  # where the last command leaves the arm
        #: The session being collected: its records say which re-take after the solve this is.
        self.session: Session | None = None

    def target(
        self, step: Step, attempt: int = 0, *, hole: int | None = None, offset_mm: ArrayLike = 0.0
    ) -> NDArray[np.float64]:
        """True joint angles γ for the step's hole (or seat), with this step's seating.

        ``hole`` names another hole of the cuboid: the stylus then sits as it sat
        in that hole's own step (pairs are consecutive steps). ``offset_mm`` (3,)
        moves the ball off its seat (a mistake). ``attempt`` is ignored: the
        seating is the step's, whichever press takes it, until the solve asks
        for the step again (:func:`solve_round`).
        """
        own = step.index if hole is None else step.index + hole - step.hole
        again = 0 if self.session is None else solve_round(self.session, step)
        rng = np.random.default_rng((self.seed, own, again) if again else (self.seed, own))
        scatter = rng.normal(0.0, self.seating_mm, 3) + np.asarray(offset_mm, dtype=np.float64)
        joints = rng.normal(0.0, self.seating_deg, 5)
        p = step.placement
        seed_gamma = None
        if isinstance(step, SpatStep):
            point = p.holes_mm[0]
            seed_gamma = step.gamma_deg[np.newaxis, :]
            if not np.any(scatter):
                return step.gamma_deg + joints
        else:
            point = p.holes_mm[step.hole if hole is None else hole]
        gamma = self.arm.solve_ik(
            (point + scatter)[np.newaxis, :],
            p.axis[np.newaxis, :],
            wrist_flipped=p.wrist_flipped,
            seed_gamma_deg=seed_gamma,
        )[0]
        return gamma + joints

    def go_to(self, gamma_deg: ArrayLike, *, press: int | None = MAIN_PEDAL) -> None:
        self.pose = np.asarray(gamma_deg, dtype=np.float64)
        self.virtual.go_to(self.pose, press=press)

    def perform(self, step: Step, attempt: int) -> None:
        self.go_to(self.target(step, attempt))

    def go_home(self) -> None:
        self.go_to(self.home_gamma, press=None)

    def press_undo(self) -> None:
        """Press the undo pedal where the arm is (a technician's second thoughts)."""
        self.go_to(self.pose, press=UNDO_PEDAL)


# ---------------------------------------------------------------------- mistakes
class MistakeKind(enum.StrEnum):
    """The mistakes :class:`MistakeOperator` makes, in the order it cycles through them."""

    WRONG_HOLE = "wrong hole"
    MIS_SEAT = "mis-seat"
    LIFTED_BALL = "lifted ball"
    DOUBLE_PRESS = "double press"


@dataclass(frozen=True)
class PlantedMistake:
    """One mistake the emulated operator makes: its kind, its step, how far off (mm)."""

    kind: MistakeKind
    step: Step
    size_mm: float
    #: Unit direction the ball is moved (mis-seat, lifted ball).
    direction: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def to_json(self) -> dict[str, Any]:
        where: dict[str, Any]
        if isinstance(self.step, SpatStep):
            where = {"place": self.step.location, "articulation": self.step.hole}
        else:
            where = {"location": self.step.location, "hole": self.step.hole}
        return {
            "kind": str(self.kind),
            "step": self.step.index,
            "record": str(self.step.kind),
            **where,
            "size_mm": round(self.size_mm, 4),
        }

    def describe(self) -> str:
        exact = (MistakeKind.WRONG_HOLE, MistakeKind.DOUBLE_PRESS)
        size = "" if self.kind in exact else f" by {self.size_mm:.2f} mm"
        return f"{self.kind}{size} at {self.step.describe()}"


def _admits(kind: MistakeKind, step: Step) -> bool:
    """Whether ``kind`` can be planted at ``step`` (see the module docstring)."""
    if kind is MistakeKind.LIFTED_BALL:
        return isinstance(step, SpatStep) and step.hole >= 1
    if kind is MistakeKind.DOUBLE_PRESS:
        if isinstance(step, SpatStep):
            return step.hole >= 1 and _other_posture(step)
        return step.kind is StepKind.INSERTION and step.hole == 1
    if isinstance(step, SpatStep):
        return False
    if step.kind is StepKind.REPEAT:
        return step.hole == 1 or step.location >= 1
    return step.hole == 1


def plan_mistakes(steps: Sequence[Step], count: int, seed: int) -> list[PlantedMistake]:
    """``count`` mistakes at distinct steps drawn from ``seed``, kinds in turn, in step order."""
    if count < 0:
        raise ValueError(f"`count` must not be negative, got {count}")
    rng = np.random.default_rng((int(seed), 0x5EED))
    kinds = list(MistakeKind)
    taken: set[int] = set()
    out: list[PlantedMistake] = []
    for k in range(count):
        for shift in range(len(kinds)):
            kind = kinds[(k + shift) % len(kinds)]
            free = [s for s in steps if s.index not in taken and _admits(kind, s)]
            if free:
                break
        else:
            raise ValueError(f"no prompt left for emulated mistake {k + 1} of {count}")
        step = free[int(rng.integers(len(free)))]
        taken.add(step.index)
        size = float(rng.uniform(*MISTAKE_MM))
        out.append(PlantedMistake(kind, step, size, _direction(kind, step, rng)))
    return sorted(out, key=lambda m: m.step.index)


def _other_posture(step: SpatStep) -> bool:
    """Whether the articulation before ``step`` is another posture than its own: the wrist
    the other way, or the stylus :data:`DOUBLE_PRESS_DEG` apart (a press twice at nearly one
    posture records what the prompt asked for)."""
    assert step.spat is not None
    a, b = step.spat.articulations[step.hole - 1], step.spat.articulations[step.hole]
    cos = float(np.clip(np.dot(a.axis, b.axis), -1.0, 1.0))
    return (
        a.wrist_flipped != b.wrist_flipped or float(np.degrees(np.arccos(cos))) > DOUBLE_PRESS_DEG
    )


def previous(step: Step) -> Step:
    """The step prompted just before ``step`` in its pair or place (a double press's pose)."""
    return replace(step, index=step.index - 1, hole=step.hole - 1)


def _direction(
    kind: MistakeKind, step: Step, rng: np.random.Generator
) -> tuple[float, float, float]:
    if kind is MistakeKind.LIFTED_BALL:
        return (0.0, 0.0, 1.0)
    if kind is MistakeKind.MIS_SEAT:
        line = step.placement.holes_mm[1] - step.placement.holes_mm[0]
        line = line / np.linalg.norm(line) * (1.0 if rng.random() < 0.5 else -1.0)
        return (float(line[0]), float(line[1]), float(line[2]))
    return (0.0, 0.0, 0.0)


class MistakeOperator:
    """An :class:`EmulatedOperator` that makes the planted mistakes (``--emulate-mistakes``).

    A mistake is made while the session holds nothing of its step yet (no
    record, no refusal): a press refused as "hold still" leaves it to make
    again, a resumed session does not make it twice.
    """

    def __init__(
        self, inner: EmulatedOperator, planted: Sequence[PlantedMistake], session: Session
    ) -> None:
        self.inner = inner
        self.planted = {m.step.index: m for m in planted}
        self.session = session
        self.made: list[PlantedMistake] = []

    def perform(self, step: Step, attempt: int) -> None:
        mistake = self.planted.get(step.index)
        if mistake is None or touched(self.session, step):
            self.inner.perform(step, attempt)
            return
        if mistake.kind is MistakeKind.DOUBLE_PRESS:
            gamma = self.inner.target(previous(step))
        elif mistake.kind is MistakeKind.WRONG_HOLE and not isinstance(step, SpatStep):
            gamma = self.inner.target(step, hole=1 - step.hole)
            if step.kind is StepKind.REPEAT and step.hole == 0:
                gamma = self.inner.target(step, hole=1)
        else:
            offset = np.array(mistake.direction) * mistake.size_mm
            gamma = self.inner.target(step, offset_mm=offset)
        if mistake not in self.made:
            self.made.append(mistake)
        self.inner.go_to(gamma)

    def go_home(self) -> None:
        self.inner.go_home()


def solve_round(session: Session, step: Step) -> int:
    """How many times the solve has asked for ``step`` again (its refusals whose reason starts
    :data:`SOLVE_RETAKE_REASON`): 0 until a re-take after the solve, then 1, …"""
    kind = str(step.kind)
    count = 0
    for r in session.refusals:
        at = r.articulation if r.refused == "spat" else r.hole
        if (r.refused, r.location, at) == (kind, step.location, step.hole):
            count += r.reason.startswith(SOLVE_RETAKE_REASON)
    return count


def touched(session: Session, step: Step) -> bool:
    """Whether the session holds any record or refusal of ``step`` (undone ones included)."""
    return session.history(str(step.kind), step.location, step.hole) > 0
