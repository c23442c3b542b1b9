"""The guided collection engine: prompt, wait for a still pedal press, check, record, repeat.

Shared by the technician's flows at the bench (``idcmmd calibrate``,
``idcmmd verify``, ``idcmmd probe pivot``). The engine

* keeps the arm streaming and feeds every reading to a
  :class:`~idcmm.calibration.collect.Collector`, which turns a press of the
  main pedal (bit 0) into the mean of a still window, or refuses it with
  "hold still";
* treats the other pedal (bit 1), or the key ``u``, as "undo the last record";
* asks the flow's ``check`` whether a reading can belong to its step (the
  flow knows the fixture and the model) and asks again with the reason if
  not; the refusal goes into the session, so a resumed run still counts it;
* writes every accepted record to the session file (append + fsync) *before*
  the next prompt, and derives the next step from the session file alone
  (:mod:`.steps`).
"""

from __future__ import annotations

import contextlib
import enum
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

from idcmm.calibration.collect import (
    Collector,
    Insertion,
    NotStillError,
    StillnessRule,
    TooFewSamplesError,
)
from idcmm.calibration.session import Session, SessionWriter
from idcmm.daemon.bench.checks import Retake, recorded_reading
from idcmm.daemon.bench.display import Display, KeyInput
from idcmm.daemon.bench.errors import GuideError, OperatorQuit
from idcmm.daemon.bench.operators import MAIN_PEDAL, UNDO_PEDAL, Operator
from idcmm.daemon.bench.steps import SpatStep, Step, StepKind, last_recorded, next_step
from idcmm.driver.arm import Arm, JointReading
from idcmm.driver.errors import ArmError

TIMER_TICKS = 1 << 14
#: The arm's timer: one tick is about 1.111 ms (protocol sheet §2).
TIMER_HZ = 900.0


class DeviceClock:
    """Seconds on the arm's own timer, unwrapped, for the still window.

    The host stamps a packet when it arrives; after a pause of the host
    (another process on the CPU) packets arrive in a burst with nearly one
    stamp, and a window in host time would reach back into the motion before
    the hold. The device timer says when each sample was taken. Packets
    without a timer fall back to the host stamp.
    """

    def __init__(self) -> None:
        self._last: int | None = None
        self._wraps = 0

    def __call__(self, reading: JointReading) -> float:
        tick = reading.t_device
        if tick is None:
            return reading.t
        if self._last is not None and tick < self._last:
            self._wraps += 1  # the stream never pauses for the 18 s a wrap takes
        self._last = tick
        return (self._wraps * TIMER_TICKS + tick) / TIMER_HZ


@dataclass(slots=True)
class _Timed:
    t: float
    joint_deg: Sequence[float]
    buttons: int


class Checker(Protocol):
    """What a flow checks its readings with (:class:`~idcmm.daemon.bench.checks.PromptChecks`)."""

    def check(self, step: Step, insertion: Insertion, session: Session) -> str | None:
        """``None`` accepts the reading as ``step``'s, a string is the reason not to."""
        ...

    def refit(self, session: Session) -> None:
        """Take in what the session holds now (after a record or an undo)."""
        ...

    def review(self, steps: Sequence[Step], session: Session) -> Retake | None:
        """A recorded reading found wrong after the fact, to refuse and take again."""
        ...


class OutcomeKind(enum.StrEnum):
    RECORDED = "recorded"
    UNDONE = "undone"
    #: The press was not still (or too short): nothing was recorded.
    REFUSED = "refused"
    #: The flow's check refused the reading (a wrong hole, a ball out of its seat).
    REJECTED = "rejected"
    NOTHING_TO_UNDO = "nothing-to-undo"


@dataclass
class Outcome:
    """What a press in answer to a prompt turned out to be."""

    kind: OutcomeKind
    step: Step | None
    message: str = ""
    insertion: Insertion | None = None


@dataclass(frozen=True)
class Phase:
    """Steps taken in order, then ``after(display)`` reports on them.

    ``stop()``, asked before each step still to take, ends the phase early
    (the flow's targets are met); its remaining steps are left untaken.
    """

    steps: Sequence[Step]
    after: Callable[[Display], None] | None = None
    stop: Callable[[], bool] | None = None


@dataclass(frozen=True)
class CollectSettings:
    """How the engine waits for presses: the still window, a time limit, whether keys count."""

    window_s: float
    max_spread_deg: float = 0.05
    #: Longest wait for one press (``None``: as long as the technician needs).
    step_timeout_s: float | None = None
    #: Read ``u``/``q`` typed on the terminal (an interactive run at a real arm).
    keys: bool = False


@dataclass
class Counts:
    """What the presses of one run turned out to be."""

    refused: int = 0
    rejected: int = 0
    undone: int = 0
    by_step: dict[int, int] = field(default_factory=dict)


class Guide:
    """Streams the arm and turns pedal presses into session records, one step at a time.

    ``check(step, insertion, session)`` returns ``None`` to accept an
    insertion or the reason to reject it. ``step_timeout_s`` bounds the wait
    for one press (``None``: wait as long as the technician needs).
    """

    def __init__(
        self,
        arm: Arm,
        writer: SessionWriter,
        display: Display,
        operator: Operator,
        *,
        rule: StillnessRule | None = None,
        checks: Checker | None = None,
        keys: KeyInput | None = None,
        step_timeout_s: float | None = None,
    ) -> None:
        self.arm = arm
        self.writer = writer
        self.display = display
        self.operator = operator
        self.collector = Collector(rule)
        self.checks = checks
        self.keys = keys
        self.step_timeout_s = step_timeout_s
        self.counts = Counts()
        self.clock = DeviceClock()

    @property
    def session(self) -> Session:
        return self.writer.session

    # -------------------------------------------------------------- streaming
    def start(self) -> None:
        """Start the fixed-rate stream the still windows are taken from."""
        self.arm.start_stream(delay_ms=0, timer=True, min_change_counts=0)
        self.collector.reset()
        self.clock = DeviceClock()

    def stop(self) -> None:
        with contextlib.suppress(ArmError):
            self.arm.stop_stream()

    def _wait_press(self) -> tuple[str, Insertion | Exception | None]:
        """Readings until a press: ("main", insertion or error), ("undo", None), ("quit", None)."""
        deadline = None if self.step_timeout_s is None else time.monotonic() + self.step_timeout_s
        buttons = self.collector.buttons
        while True:
            if self.keys is not None:
                key = self.keys.poll()
                if key in ("u", "undo"):
                    return "undo", None
                if key in ("q", "quit"):
                    return "quit", None
            if deadline is not None and time.monotonic() > deadline:
                raise GuideError(f"no pedal press within {self.step_timeout_s:.0f} s")
            ev = self.arm.next_event(0.1)
            if not isinstance(ev, JointReading):
                continue
            pressed = ev.buttons & ~buttons
            buttons = ev.buttons
            result: Insertion | Exception | None
            try:
                result = self.collector.feed(_Timed(self.clock(ev), ev.joint_deg, ev.buttons))
            except (NotStillError, TooFewSamplesError) as exc:
                result = exc
            if pressed & UNDO_PEDAL:
                return "undo", None
            if pressed & MAIN_PEDAL and result is not None:
                return "main", result

    # ------------------------------------------------------------------ steps
    def take(self, step: Step, steps: Sequence[Step], attempt: int = 0) -> Outcome:
        """Have ``step`` performed and wait for its press; record it if it is good."""
        if step.from_home:
            self.operator.go_home()
        self.operator.perform(step, attempt)
        what, result = self._wait_press()
        if what == "quit":
            raise OperatorQuit("stopped at the operator's request")
        if what == "undo":
            return self.undo(steps)
        if isinstance(result, NotStillError):
            self.counts.refused += 1
            return Outcome(OutcomeKind.REFUSED, step, f"{result}: press again with the arm still")
        if isinstance(result, Exception):
            self.counts.refused += 1
            return Outcome(OutcomeKind.REFUSED, step, str(result))
        assert isinstance(result, Insertion)
        if self.checks is not None:
            reason = self.checks.check(step, result, self.session)
            if reason is not None:
                self.counts.rejected += 1
                self._refuse(step, reason, result.joint_deg)
                return Outcome(OutcomeKind.REJECTED, step, reason, result)
        if isinstance(step, SpatStep):
            self.writer.spat(
                place=step.location,
                articulation=step.hole,
                joint_deg=result.joint_deg,
                joint_std_deg=result.joint_std_deg,
                samples=result.samples,
            )
        else:
            self.writer.insertion(
                location=step.location,
                hole=step.hole,
                validation=step.validation,
                kind=_hole_kind(step),
                joint_deg=result.joint_deg,
                joint_std_deg=result.joint_std_deg,
                samples=result.samples,
            )
        return Outcome(OutcomeKind.RECORDED, step, "", result)

    def _refuse(self, step: Step, reason: str, joint_deg: Sequence[float]) -> None:
        _refuse(self.writer, step, reason, joint_deg)

    def _cancel(self, step: Step) -> None:
        _cancel(self.writer, step)

    def review(self, steps: Sequence[Step]) -> Retake | None:
        """Refit the checks to the session; refuse (and undo) what now stands out."""
        if self.checks is None:
            return None
        self.checks.refit(self.session)
        retake = self.checks.review(steps, self.session)
        if retake is None:
            return None
        retract(self.writer, retake.steps, retake.reason)
        self.counts.rejected += 1
        self.checks.refit(self.session)
        return retake

    def summary(self, count: int, noun: str, seconds: float) -> str:
        c = self.counts
        return (
            f"collected {count} {noun} in {seconds:.1f} s ({c.refused} refused as not "
            f"still, {c.rejected} rejected as implausible, {c.undone} undone)"
        )

    def undo(self, steps: Sequence[Step]) -> Outcome:
        """Cancel the latest record of this flow (an ``undo`` record in the session file)."""
        last = last_recorded(steps, self.session)
        if last is None:
            return Outcome(OutcomeKind.NOTHING_TO_UNDO, None, "nothing to undo")
        self._cancel(last)
        self.counts.undone += 1
        return Outcome(OutcomeKind.UNDONE, last, f"undone: {last.describe()}")

    def run(
        self,
        steps: Sequence[Step],
        *,
        prompt: Callable[[Step, int], str],
        progress: Callable[[Outcome], str | None] | None = None,
        stop: Callable[[], bool] | None = None,
        max_attempts: int = 20,
    ) -> None:
        """Every step not yet in the session, in order, until the last is recorded (or ``stop``)."""
        attempts = self.counts.by_step
        while True:
            step = next_step(steps, self.session)
            if step is None or (stop is not None and stop()):
                return
            attempt = attempts.get(step.index, 0)
            if attempt >= max_attempts:
                raise GuideError(f"{step.describe()}: {attempt} attempts without a good one")
            self.display.line(prompt(step, attempt))
            outcome = self.take(step, steps, attempt)
            attempts[step.index] = attempt + 1
            if outcome.kind is not OutcomeKind.RECORDED:
                self.display.line(f"  ✗ {outcome.message}")
            if outcome.kind in (OutcomeKind.RECORDED, OutcomeKind.UNDONE):
                retake = self.review(steps)
                if retake is not None:
                    self.display.line(f"  ✗ {retake.reason}")
            if progress is not None:
                text = progress(outcome)
                if text:
                    self.display.status(text)


def retract(writer: SessionWriter, steps: Sequence[Step], reason: str) -> None:
    """Refuse and undo the recorded reading of each of ``steps`` (a refusal, then an undo in
    the session file), so that they are taken again and the session counts them as re-takes."""
    for step in steps:
        reading = recorded_reading(writer.session, step)
        if reading is not None:
            _refuse(writer, step, reason, reading)
            _cancel(writer, step)


def _refuse(writer: SessionWriter, step: Step, reason: str, joint_deg: Sequence[float]) -> None:
    writer.refusal(
        refused="spat" if isinstance(step, SpatStep) else _hole_kind(step),
        location=step.location,
        index=step.hole,
        reason=reason,
        joint_deg=joint_deg,
    )


def _cancel(writer: SessionWriter, step: Step) -> None:
    if isinstance(step, SpatStep):
        writer.undo_spat(place=step.location, articulation=step.hole)
    else:
        writer.undo(kind=_hole_kind(step), location=step.location, hole=step.hole)


def _hole_kind(step: Step) -> Literal["insertion", "repeat"]:
    return "repeat" if step.kind is StepKind.REPEAT else "insertion"


def collect(
    arm: Arm,
    writer: SessionWriter,
    display: Display,
    operator: Operator,
    phases: Sequence[Phase],
    *,
    prompt: Callable[[Step, int], str],
    settings: CollectSettings,
    progress: Callable[[Outcome], str | None] | None = None,
    checks: Checker | None = None,
) -> Guide:
    """A guided flow's whole collection: stream, take each phase's missing steps, stop.

    Every step of a phase not yet in the session is taken in order (until the
    phase's ``stop``), then its ``after(display)`` reports on it. An earlier
    phase's step that a review refused after the fact is taken again first
    (the steps a ``stop`` skipped are not). Returns the
    guide (its counts of refusals, rejections and undos).
    """
    rule = StillnessRule(window_s=settings.window_s, max_spread_deg=settings.max_spread_deg)
    keys = KeyInput(enabled=settings.keys)
    guide = Guide(
        arm,
        writer,
        display,
        operator,
        rule=rule,
        checks=checks,
        keys=keys,
        step_timeout_s=settings.step_timeout_s,
    )
    guide.start()
    if checks is not None:
        checks.refit(writer.session)
    try:
        before: list[Step] = []  # the earlier phases' steps taken (a review may undo one)
        for phase in phases:
            steps = [*before, *phase.steps]
            guide.run(steps, prompt=prompt, progress=progress, stop=phase.stop)
            if phase.after is not None:
                phase.after(display)
            before += [s for s in phase.steps if s.done_in(writer.session)]
    finally:
        guide.stop()
        keys.close()
    return guide
