"""Where a bench flow's arm comes from: a real one on a port, or the emulated paper arm.

The choice is made once, at the command boundary (:func:`arm_source`); the
flows ask the source what differs instead of asking whether they emulate:

* how printed commands name the arm (``--port URL`` / ``--emulate``);
* the arm's true model, which only an emulated arm has: its virtual operator
  moves by it, so the plan's joint angles come from it, and ``verify`` shows
  what a perfect calibration reaches on the same readings;
* who performs the prompts (a person; the virtual operator, with the
  mistakes of ``--emulate-mistakes``);
* how presses are waited for (the still window, a time limit, keys);
* where an emulated run keeps its files and its installed calibration.
"""

from __future__ import annotations

import contextlib
import logging
import shlex
import tempfile
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack
from pathlib import Path
from typing import Protocol

from idcmm.calibration.model import KinematicModel
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import Session
from idcmm.calibration.simulation.operator import VirtualOperator
from idcmm.calibration.simulation.virtual_arm import PAPER_NOISE_DEG
from idcmm.daemon.bench.display import Display
from idcmm.daemon.bench.engine import CollectSettings
from idcmm.daemon.bench.errors import GuideError
from idcmm.daemon.bench.install import emulated_install_path
from idcmm.daemon.bench.operators import (
    EmulatedOperator,
    HumanOperator,
    MistakeOperator,
    Operator,
    PlantedMistake,
    plan_mistakes,
)
from idcmm.daemon.bench.options import ArmOptions, StillOptions
from idcmm.daemon.bench.steps import Step
from idcmm.daemon.emulated import EMULATED_SERIAL
from idcmm.driver.arm import Arm, ArmInfo
from idcmm.driver.errors import ArmError

log = logging.getLogger(__name__)

#: Encoder resolution of the emulated arm: the 14-bit field's maximum on every
#: joint. The 3DX's 4096-count wrist (0.088° a count) is far coarser than the
#: paper's 0.004° reading noise and would hide what calibration gains.
EMULATED_COUNTS_PER_REV = (16384,) * 5
#: The still window before a press (s): a person holds a while, the virtual operator briefly.
BENCH_WINDOW_S = 0.25


EMULATED_WINDOW_S = 0.1
#: An emulated press that does not come within this many seconds is a fault, not patience.
EMULATED_STEP_TIMEOUT_S = 10.0
#: The preset the emulated arm moves by (its EEPROM holds ``paper-nominal``).
EMULATED_TRUE = "paper-true"

#: What tests may put around the emulated operator (it must do what the prompts say).
OperatorWrap = Callable[[Operator], Operator]


class ArmSource(Protocol):
    """Where the arm comes from; see the module docstring."""

    #: How printed commands name this arm ("--port URL", "--emulate").
    flag: str
    #: The arm's true model, when it is known (an emulated arm); else ``None``.
    true_model: KinematicModel | None
    #: Where an emulated arm's calibration is installed; ``None``: the daemon's settings say.
    own_calibration: Path | None
    settings: CollectSettings

    def connect(self, stack: ExitStack, seed: int) -> tuple[Arm, ArmInfo]:
        """The open, identified arm (``stack`` closes it)."""
        ...

    def operator(self, steps: Sequence[Step], session: Session) -> Operator:
        """Who carries out ``steps`` (after :meth:`connect`)."""
        ...

    def workdir(self, prefix: str) -> Path:
        """The folder a new session without ``--session`` goes to."""
        ...

    @property
    def mistakes(self) -> list[PlantedMistake]:
        """The mistakes the operator was told to make (emulated), in step order."""
        ...


class BenchArm:
    """A real arm on a serial port, operated by a person."""

    true_model: KinematicModel | None = None
    own_calibration: Path | None = None

    def __init__(self, arm: ArmOptions, still: StillOptions, *, interactive: bool) -> None:
        self.options = arm
        self.flag = f"--port {shlex.quote(arm.port)}" if arm.port else ""
        self.settings = CollectSettings(
            window_s=still.window_s or BENCH_WINDOW_S,
            max_spread_deg=still.max_spread_deg,
            keys=interactive,
        )

    def connect(self, stack: ExitStack, seed: int) -> tuple[Arm, ArmInfo]:
        if not self.options.port:
            raise GuideError("no arm: pass --port URL (e.g. /dev/microscribe) or --emulate")
        arm, info = connect(self.options.port, baudrate=self.options.baud)
        stack.callback(arm.close)
        return arm, info

    def operator(self, steps: Sequence[Step], session: Session) -> Operator:
        return HumanOperator()

    def workdir(self, prefix: str) -> Path:
        return Path.cwd()

    @property
    def mistakes(self) -> list[PlantedMistake]:
        return []


class EmulatedBench:
    """The emulated paper arm on a pseudo-terminal, and its virtual operator.

    Nominal Table 1 in its EEPROM, true Table 2 in its joints. ``wrap`` (tests)
    goes around the operator; ``arm.emulate_mistakes`` plants a person's mistakes.
    """

    flag = "--emulate"

    def __init__(
        self, arm: ArmOptions, still: StillOptions, *, wrap: OperatorWrap | None = None
    ) -> None:
        self.options = arm
        self.wrap = wrap
        self.true_model: KinematicModel | None = load_preset(EMULATED_TRUE)
        self.own_calibration: Path | None = emulated_install_path()
        self.settings = CollectSettings(
            window_s=still.window_s or EMULATED_WINDOW_S,
            max_spread_deg=still.max_spread_deg,
            step_timeout_s=EMULATED_STEP_TIMEOUT_S,
        )
        self._operator: EmulatedOperator | None = None
        self._seed = 0
        self._planted: list[PlantedMistake] = []

    def connect(self, stack: ExitStack, seed: int) -> tuple[Arm, ArmInfo]:
        assert self.true_model is not None
        path, self._operator = stack.enter_context(
            emulated_arm(
                self.true_model,
                load_preset("paper-nominal"),
                seed=seed,
                serial=self.options.emulate_serial or EMULATED_SERIAL,
                offset_deg=self.options.emulate_offset_deg,
            )
        )
        self._seed = seed
        arm, info = connect(path, baudrate=self.options.baud)
        stack.callback(arm.close)
        return arm, info

    def operator(self, steps: Sequence[Step], session: Session) -> Operator:
        assert self._operator is not None, "connect first"
        self._operator.session = session  # a re-take after the solve is a new seating
        operator: Operator = self._operator
        if self.options.emulate_mistakes:
            try:
                self._planted = plan_mistakes(steps, self.options.emulate_mistakes, self._seed)
            except ValueError as exc:
                raise GuideError(f"--emulate-mistakes: {exc}") from None
            operator = MistakeOperator(self._operator, self._planted, session)
        return self.wrap(operator) if self.wrap is not None else operator

    def workdir(self, prefix: str) -> Path:
        return Path(tempfile.mkdtemp(prefix=prefix))

    @property
    def mistakes(self) -> list[PlantedMistake]:
        return list(self._planted)


def arm_source(
    arm: ArmOptions, still: StillOptions, *, interactive: bool, wrap: OperatorWrap | None = None
) -> ArmSource:
    """The one decision between a real arm and the emulated one."""
    if arm.emulate:
        return EmulatedBench(arm, still, wrap=wrap)
    return BenchArm(arm, still, interactive=interactive)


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
    offset_deg: tuple[float, ...] | None = None,
) -> Iterator[tuple[str, EmulatedOperator]]:
    """An emulated arm on a pseudo-terminal whose operator does what the prompts say.

    Its EEPROM holds ``nominal`` as a DH0.5 block, its joints move as
    ``true_model`` (each reading ``offset_deg`` off, when given: a drifted
    arm); yields the slave path (open it with :class:`Arm`) and the operator.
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
        emulator_url(seed=seed, serial=serial or None, offset_deg=offset_deg),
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
