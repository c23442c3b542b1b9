"""The guided collection engine: prompt, wait for a still pedal press, record, repeat.

Shared by the technician's flows at the bench (``idcmmd calibrate``, and
``idcmmd verify`` after it). One *step* is one insertion the operator is asked
for: "insert the stylus in hole 0 of the cuboid at location 17, press the
pedal". The engine

* keeps the arm streaming and feeds every reading to a
  :class:`~idcmm.calibration.collect.Collector`, which turns a press of the
  main pedal (bit 0) into the mean of a still window, or refuses it with
  "hold still";
* treats the other pedal (bit 1), or the key ``u``, as "undo the last record";
* asks the flow's ``check`` whether an insertion is plausible (the flow
  knows the fixture) and asks again with the reason if it is not;
* writes every accepted record to the session file (append + fsync) *before*
  the next prompt, and derives the next step from the session file alone, so
  a killed run resumed from its file continues exactly where it stopped:
  nothing lost, nothing doubled.

Who performs a step is an :class:`Operator`: a person (the prompt is the whole
job) or, with ``--emulate``, an :class:`EmulatedOperator` that moves the
emulator's virtual arm into the hole and presses its virtual pedal; the
readings then come back over the real pseudo-terminal protocol exactly as
from hardware. The emulated seating error of step ``i`` comes from a random
generator seeded with ``(seed, i)``, never from the clock, and the
virtual arm holds perfectly still, so an emulated session is reproducible
record for record (the encoders quantise each still pose to one count).
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import select
import sys
import threading
import time
from collections.abc import Callable, Collection, Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, Protocol, TextIO

import numpy as np

from idcmm.calibration.collect import (
    Collector,
    Insertion,
    NotStillError,
    StillnessRule,
    TooFewSamplesError,
)
from idcmm.calibration.fixture import Placement
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.session import Session, SessionWriter
from idcmm.calibration.simulation.operator import VirtualOperator
from idcmm.calibration.simulation.virtual_arm import PAPER_NOISE_DEG, VirtualArm
from idcmm.driver.arm import Arm, ArmInfo, JointReading
from idcmm.driver.errors import ArmError

if TYPE_CHECKING:
    from idcmm.calibration.fixture import SpatPlace

log = logging.getLogger(__name__)

MAIN_PEDAL = 0x01
UNDO_PEDAL = 0x02
#: Encoder resolution of the emulated arm: the 14-bit field's maximum on every
#: joint. The 3DX's 4096-count wrist (0.088° a count) is far coarser than the
#: paper's 0.004° reading noise and would hide what calibration gains.
EMULATED_COUNTS_PER_REV = (16384,) * 5


class GuideError(RuntimeError):
    """The flow cannot go on (no arm, a refused session, the operator quit)."""


class OperatorQuit(GuideError):
    """The operator asked to stop; everything recorded so far is in the session file."""


# ----------------------------------------------------------------------- display
class Display:
    """Prompts and progress for a terminal, degrading to plain lines for logs and CI.

    On a terminal the progress line is rewritten in place; otherwise each
    progress update is a line of its own, printed only when it changes.
    ``assume_yes`` answers every question with its default (``--yes``).
    """

    def __init__(
        self,
        out: TextIO | None = None,
        *,
        tty: bool | None = None,
        assume_yes: bool = False,
        answers: TextIO | None = None,
    ) -> None:
        self.out = out if out is not None else sys.stdout
        self.tty = bool(tty if tty is not None else _isatty(self.out))
        self.assume_yes = assume_yes
        self.answers = answers if answers is not None else sys.stdin
        self._status = ""

    def _clear_status(self) -> None:
        if self.tty and self._status:
            self.out.write("\r\x1b[K")
        self._status = "" if self.tty else self._status

    def line(self, text: str = "") -> None:
        self._clear_status()
        self.out.write(text + "\n")
        self.out.flush()

    def status(self, text: str) -> None:
        """The progress line: in place on a terminal, a plain line (when changed) otherwise."""
        if text == self._status:
            return
        if self.tty:
            self.out.write("\r\x1b[K" + text)
        else:
            self.out.write(text + "\n")
        self._status = text
        self.out.flush()

    def ask(self, question: str, default: bool) -> bool:
        """A yes/no question; ``--yes`` (or end of input) takes the default."""
        hint = "[Y/n]" if default else "[y/N]"
        if self.assume_yes:
            self.line(f"{question} {hint} {'yes' if default else 'no'} (--yes)")
            return default
        self._clear_status()
        self.out.write(f"{question} {hint} ")
        self.out.flush()
        reply = self.answers.readline()
        if not reply:
            self.out.write("\n")
            return default
        reply = reply.strip().lower()
        return default if not reply else reply in ("y", "yes", "j", "ja", "o", "oui")


def _isatty(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class KeyInput:
    """Lines typed on a terminal while the flow waits for the pedal: ``u`` undo, ``q`` quit.

    Reads ``stdin`` on a daemon thread only when it is a terminal and the
    flow is interactive; otherwise :meth:`poll` always returns ``None``.
    """

    def __init__(self, stream: TextIO | None = None, *, enabled: bool = True) -> None:
        self._queue: queue.Queue[str] = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        stream = stream if stream is not None else sys.stdin
        if enabled and _isatty(stream):
            self._stream = stream
            self._thread = threading.Thread(target=self._run, name="guide-keys", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        fd = self._stream.fileno()
        while not self._stop.is_set():
            ready, _, _ = select.select([fd], [], [], 0.2)
            if not ready:
                continue
            line = os.read(fd, 256).decode(errors="replace")
            if not line:
                return
            for word in line.split():
                self._queue.put(word.lower())

    def poll(self) -> str | None:
        try:
            return self._queue.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)


# ------------------------------------------------------------------------- steps
@dataclass(frozen=True)
class Step:
    """One insertion to ask for: a repeat or a fixture location's hole."""

    index: int  # position in the flow (seeds the emulated operator)
    kind: Literal["repeat", "insertion", "spat"]
    location: int
    hole: int
    placement: Placement
    validation: bool = False
    #: Return the arm to its home rest before this step (between repeats).
    from_home: bool = False

    def done_in(self, session: Session) -> bool:
        if self.kind == "repeat":
            return any((r.location, r.hole) == (self.location, self.hole) for r in session.repeats)
        return (self.location, self.hole) in session.insertions

    def partner(self, session: Session) -> tuple[float, ...] | None:
        """The readings of the other hole of the same location or repetition, if recorded."""
        other = 1 - self.hole
        if self.kind == "repeat":
            for r in session.repeats:
                if (r.location, r.hole) == (self.location, other):
                    return tuple(r.joint_deg)
            return None
        rec = session.insertions.get((self.location, other))
        return tuple(rec.joint_deg) if rec is not None else None


@dataclass(frozen=True)
class SpatStep(Step):
    """One articulation at a conical seat: ``location`` is the place, ``hole`` the articulation.

    Recorded as the session's ``spat`` records; ``spat`` is the planned place
    (its point, and each articulation's stylus direction and joint angles).
    """

    spat: SpatPlace | None = None

    def done_in(self, session: Session) -> bool:
        return (self.location, self.hole) in session.spat

    def partner(self, session: Session) -> tuple[float, ...] | None:
        return None

    def describe(self) -> str:
        """How the guide names this step (undo messages, retries)."""
        return f"{self.test_name} place {self.location}, articulation {self.hole}"

    @property
    def test_name(self) -> str:
        return "articulation test" if self.validation else "cone seat"

    @property
    def gamma_deg(self) -> np.ndarray:
        assert self.spat is not None
        return np.array(self.spat.articulations[self.hole].gamma_deg)


def spat_steps(
    places: Sequence[SpatPlace],
    *,
    start: int,
    validation: bool = False,
    held_out: Collection[int] = (),
) -> list[SpatStep]:
    """Every articulation of every place, in order, indexed from ``start``.

    ``validation`` marks every place as the articulation *test* (``idcmmd
    verify``); ``held_out`` only those places (the calibration's cone seat is
    training data but for the places it keeps to check the result).
    """
    steps: list[SpatStep] = []
    for p, place in enumerate(places):
        test = validation or p in held_out
        for k in range(len(place.articulations)):
            seat = _seat(place, k)
            steps.append(SpatStep(start + len(steps), "spat", p, k, seat, test, spat=place))
    return steps


def _seat(place: SpatPlace, k: int) -> Placement:
    """The conical seat as a one-point 'placement' (what a Step carries)."""
    a = place.articulations[k]
    holes = np.array([place.point_mm, place.point_mm])
    axis = np.array(a.axis)
    holes.setflags(write=False)
    axis.setflags(write=False)
    return Placement(holes, axis, 0.0, place.point_mm[2], a.wrist_flipped)


def next_step(steps: Sequence[Step], session: Session) -> Step | None:
    """The first step the session file does not hold yet (``None``: all done)."""
    for step in steps:
        if not step.done_in(session):
            return step
    return None


def last_recorded(steps: Sequence[Step], session: Session) -> Step | None:
    """The step an undo cancels: the latest recorded one before the next to do."""
    nxt = next_step(steps, session)
    end = nxt.index if nxt is not None else len(steps)
    for step in reversed(steps[:end]):
        if step.done_in(session):
            return step
    return None


# --------------------------------------------------------------------- operators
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

    ``seating_deg`` is the standard deviation of each seating (the stylus
    never sits twice the same in a hole; the paper's reading noise), drawn
    per step from ``(seed, index)``.
    """

    def __init__(
        self,
        virtual: VirtualOperator,
        true_model: KinematicModel,
        *,
        seed: int,
        home_gamma_deg: Sequence[float],
        seating_deg: float = PAPER_NOISE_DEG,
    ) -> None:
        self.virtual = virtual
        self.arm = VirtualArm(true_model, noise_deg=0.0)
        self.seed = int(seed)
        self.seating_deg = float(seating_deg)
        self.home_gamma = np.array(home_gamma_deg, dtype=np.float64)
        self.pose = self.home_gamma.copy()  # where the last command leaves the arm

    def target(self, step: Step, attempt: int, *, hole: int | None = None) -> np.ndarray:
        """True joint angles γ for the step's hole, with this step's seating error."""
        h = step.hole if hole is None else hole
        p = step.placement
        gamma = self.arm.solve_ik(
            p.holes_mm[h][np.newaxis, :], p.axis[np.newaxis, :], wrist_flipped=p.wrist_flipped
        )[0]
        # Seeded by the step alone: a retake after "hold still" seats the same way,
        # so an interrupted and resumed session records exactly the same readings.
        rng = np.random.default_rng((self.seed, step.index))
        return gamma + rng.normal(0.0, self.seating_deg, gamma.shape)

    def go_to(self, gamma_deg: np.ndarray, *, press: int | None = MAIN_PEDAL) -> None:
        self.pose = np.asarray(gamma_deg, dtype=np.float64)
        self.virtual.go_to(self.pose, press=press)

    def perform(self, step: Step, attempt: int) -> None:
        if isinstance(step, SpatStep):
            # The planned articulation is already in joint angles; each attempt seats anew.
            rng = np.random.default_rng((self.seed, step.index, attempt))
            gamma = step.gamma_deg
            self.go_to(gamma + rng.normal(0.0, self.seating_deg, gamma.shape))
            return
        self.go_to(self.target(step, attempt))

    def go_home(self) -> None:
        self.go_to(self.home_gamma, press=None)

    def press_undo(self) -> None:
        """Press the undo pedal where the arm is (a technician's second thoughts)."""
        self.go_to(self.pose, press=UNDO_PEDAL)


# ------------------------------------------------------------------------ engine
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


@dataclass(frozen=True, slots=True)
class _Timed:
    t: float
    joint_deg: Sequence[float]
    buttons: int


Check = Callable[[Step, Insertion, Session], str | None]


@dataclass
class Outcome:
    """What a press in answer to a prompt turned out to be."""

    kind: Literal["recorded", "undone", "refused", "rejected", "nothing-to-undo"]
    step: Step | None
    message: str = ""
    insertion: Insertion | None = None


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
        check: Check | None = None,
        keys: KeyInput | None = None,
        step_timeout_s: float | None = None,
    ) -> None:
        self.arm = arm
        self.writer = writer
        self.display = display
        self.operator = operator
        self.collector = Collector(rule)
        self.check = check
        self.keys = keys
        self.step_timeout_s = step_timeout_s
        self.refusals = 0
        self.rejections = 0
        self.undos = 0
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
            self.refusals += 1
            return Outcome("refused", step, f"{result}: press again with the arm still")
        if isinstance(result, Exception):
            self.refusals += 1
            return Outcome("refused", step, str(result))
        assert isinstance(result, Insertion)
        if self.check is not None:
            reason = self.check(step, result, self.session)
            if reason is not None:
                self.rejections += 1
                return Outcome("rejected", step, reason, result)
        measured = {
            "joint_deg": result.joint_deg,
            "joint_std_deg": result.joint_std_deg,
            "samples": result.samples,
        }
        if isinstance(step, SpatStep):
            self.writer.spat(place=step.location, articulation=step.hole, **measured)
        else:
            self.writer.insertion(
                location=step.location,
                hole=step.hole,
                validation=step.validation,
                kind=step.kind,  # type: ignore[arg-type]
                **measured,
            )
        return Outcome("recorded", step, "", result)

    def summary(self, count: int, noun: str, seconds: float) -> str:
        return (
            f"collected {count} {noun} in {seconds:.1f} s ({self.refusals} refused as not "
            f"still, {self.rejections} rejected as implausible, {self.undos} undone)"
        )

    def undo(self, steps: Sequence[Step]) -> Outcome:
        """Cancel the latest record of this flow (an ``undo`` record in the session file)."""
        last = last_recorded(steps, self.session)
        if last is None:
            return Outcome("nothing-to-undo", None, "nothing to undo")
        if isinstance(last, SpatStep):
            self.writer.undo_spat(place=last.location, articulation=last.hole)
        else:
            self.writer.undo(kind=last.kind, location=last.location, hole=last.hole)  # type: ignore[arg-type]
        self.undos += 1
        return Outcome("undone", last, f"undone: {describe_step(last)}")

    def run(
        self,
        steps: Sequence[Step],
        *,
        prompt: Callable[[Step, int], str],
        progress: Callable[[Outcome], str | None] | None = None,
        max_attempts: int = 20,
    ) -> None:
        """Every step not yet in the session, in order, until the last is recorded."""
        attempts: dict[int, int] = {}
        while True:
            step = next_step(steps, self.session)
            if step is None:
                return
            attempt = attempts.get(step.index, 0)
            if attempt >= max_attempts:
                raise GuideError(f"{describe_step(step)}: {attempt} attempts without a good one")
            self.display.line(prompt(step, attempt))
            outcome = self.take(step, steps, attempt)
            attempts[step.index] = attempt + 1
            if outcome.kind != "recorded":
                self.display.line(f"  ✗ {outcome.message}")
            if progress is not None:
                text = progress(outcome)
                if text:
                    self.display.status(text)


def collect(
    arm: Arm,
    writer: SessionWriter,
    display: Display,
    operator: Operator,
    phases: Sequence[tuple[Sequence[Step], Callable[[Display], None] | None]],
    *,
    prompt: Callable[[Step, int], str],
    progress: Callable[[Outcome], str | None] | None = None,
    check: Check | None = None,
    emulated: bool,
    interactive: bool,
    window_s: float | None = None,
    max_spread_deg: float = 0.05,
) -> Guide:
    """A guided flow's whole collection: stream, take each phase's missing steps, stop.

    ``phases`` are ``(steps, after)``: every step of a phase not yet in the
    session is taken in order, then ``after(display)`` (if given) reports on
    it. The still window is 0.25 s at the bench and 0.1 s emulated (the
    virtual operator holds still only briefly) unless ``window_s`` says;
    keys are read only from an interactive terminal. Returns the guide (its
    counts of refusals, rejections and undos) once every step is recorded.
    """
    rule = StillnessRule(
        window_s=window_s or (0.1 if emulated else 0.25), max_spread_deg=max_spread_deg
    )
    keys = KeyInput(enabled=interactive and not emulated)
    guide = Guide(
        arm,
        writer,
        display,
        operator,
        rule=rule,
        check=check,
        keys=keys,
        step_timeout_s=10.0 if emulated else None,
    )
    guide.start()
    try:
        for steps, after in phases:
            guide.run(steps, prompt=prompt, progress=progress)
            if after is not None:
                after(display)
    finally:
        guide.stop()
        keys.close()
    return guide


def describe_step(step: Step) -> str:
    describe = getattr(step, "describe", None)  # steps of other kinds (verify's SPAT) say it
    if describe is not None:
        return str(describe())
    if step.kind == "repeat":
        return f"repeat {step.location + 1}, hole {step.hole}"
    role = "validation location" if step.validation else "location"
    return f"{role} {step.location}, hole {step.hole}"


# --------------------------------------------------------------------- arm setup
def connect(url: str, *, baudrate: int = 115200, timeout: float = 1.0) -> tuple[Arm, ArmInfo]:
    """Open and identify the arm on ``url``; a fault becomes a :class:`GuideError`."""
    arm = Arm(url, baudrate=baudrate, timeout=timeout)
    try:
        info = arm.open()
    except (ArmError, ValueError) as exc:
        arm.close()
        raise GuideError(f"cannot talk to the arm on {url}: {exc}") from exc
    return arm, info


def check_homed(arm: Arm, display: Display, *, home_now: bool, homed: bool | None) -> None:
    """Make sure the encoders count from the home pose before any insertion is taken.

    The arm cannot tell whether it was at home when its registers were
    loaded (at power-on or by HOME_POS), so the technician vouches for it:
    ``home_now`` sends HOME_POS (the arm must sit in its home rest); otherwise
    the question is asked (``--yes`` takes "yes, it was powered on at home").
    ``homed`` is what the arm itself reports, where it can: ``False`` refuses.
    """
    if homed is False:
        raise GuideError(
            "the arm says it was never homed: put it in its home rest (stylus in its holder, "
            "counterweight up) and run again with --home"
        )
    if home_now:
        try:
            arm.home()
        except ArmError as exc:
            raise GuideError(f"HOME_POS failed: {exc}") from exc
        display.line("Homed: the encoders now count from the home rest.")
        return
    if not display.ask(
        "Was the arm switched on in its home rest (stylus in its holder, counterweight up)?", True
    ):
        raise GuideError(
            "the arm is not homed: put it in its home rest and run again with --home "
            "(or switch it off and on in the rest)"
        )


@contextlib.contextmanager
def emulated_arm(
    true_model: KinematicModel,
    nominal: KinematicModel,
    *,
    seed: int,
    serial: str | None = None,
    move_s: float = 0.05,
    settle_s: float = 0.02,
    hold_s: float = 0.12,
    press_s: float = 0.02,
    seating_deg: float = PAPER_NOISE_DEG,
) -> Iterator[tuple[str, EmulatedOperator]]:
    """An emulated arm on a pseudo-terminal whose operator does what the prompts say.

    Its EEPROM holds ``nominal`` as a DH0.5 block, its joints move as
    ``true_model``; yields the slave path (open it with :class:`Arm`) and the
    operator.
    """
    from idcmm.calibration.sdk import dh05_from_model
    from idcmm.calibration.simulation.demo_arm import DemoArm
    from idcmm.driver.params import DH05Block
    from idcmm.driver.urlhandler.protocol_emulator import (
        EmulatedArm,
        emulator_for_url,
        emulator_url,
    )

    home = DemoArm.CENTER_DEG
    virtual = VirtualOperator(
        true_model,
        seed=seed,
        noise_deg=0.0,
        jitter_deg=0.0,
        move_s=move_s,
        settle_s=settle_s,
        hold_s=hold_s,
        press_s=press_s,
        home_gamma_deg=home,
    )
    alpha, a, d, beta = dh05_from_model(nominal)
    emu = emulator_for_url(
        emulator_url(seed=seed, serial=serial or None),
        arm=EmulatedArm(
            virtual,
            dh05=DH05Block(tuple(alpha), tuple(a), tuple(d), beta),
            counts_per_rev=EMULATED_COUNTS_PER_REV,
        ),
    )
    try:
        path = emu.serve_pty()
        log.info("emulated arm on %s", path)
        yield (
            path,
            EmulatedOperator(
                virtual, true_model, seed=seed, home_gamma_deg=home, seating_deg=seating_deg
            ),
        )
    finally:
        emu.stop()
