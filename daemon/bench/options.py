"""The guided bench commands' options: declared once on argparse, then typed values.

``calibrate``, ``verify`` and ``probe pivot`` connect to an arm the same way
and take readings with the same still window, so they declare those options
once here (:func:`add_arm_options`, :func:`add_still_options`). At the command
boundary the namespace becomes frozen values (:func:`bench_options`,
:func:`install_options` and each flow's own); the flows never see argparse.

:class:`Remembered` is what a session keeps of the options that shape its
outcome (where the result goes, what it is judged against): ``--resume`` uses
them unless the command line names them again, and the command printed to
continue an interrupted run names them all.
"""

from __future__ import annotations

import argparse
import math
import shlex
from collections.abc import Iterator
from dataclasses import dataclass, fields
from typing import Any, TypeVar

from idcmm.daemon.argtypes import number, seconds
from idcmm.daemon.errors import UsageError

T = TypeVar("T")


def require_arm(args: argparse.Namespace, otherwise: str) -> None:
    """Refuse a guided command given neither ``--port``, ``--emulate`` nor ``--resume``."""
    if not (args.port or args.emulate or args.resume):
        raise UsageError(
            f"no arm: pass --port URL (e.g. /dev/microscribe) or --emulate {otherwise}"
        )


def add_arm_options(parser: Any, *, emulate_help: str) -> None:
    """``--port | --emulate``, ``--baud``, ``--home`` and the emulated arm's serial and mistakes."""
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--port", metavar="URL", help="the arm's serial port or pyserial URL")
    where.add_argument("--emulate", action="store_true", help=emulate_help)
    parser.add_argument("--baud", type=int, default=115200, metavar="B", help="baud rate (115200)")
    parser.add_argument(
        "--emulate-serial", metavar="SERIAL", help="the emulated arm's serial (EMU-PAPER)"
    )
    parser.add_argument(
        "--emulate-mistakes",
        type=int,
        default=0,
        metavar="N",
        help="with --emulate: the virtual operator makes N of a person's mistakes (a wrong "
        "hole, an insertion not fully seated, a ball lifted out of the seat, the pedal "
        "pressed twice, in turn) at prompts drawn from --seed (0)",
    )
    parser.add_argument(
        "--emulate-offset-deg",
        type=joint_offsets,
        metavar="A,B,C,D,E",
        help="with --emulate: every reading of joints 1-5 that many degrees off, zeros that "
        "moved since the calibration (e.g. 0,0.02,0,0,0: joint 2 drifted 0.02°)",
    )
    parser.add_argument(
        "--home", action="store_true", help="send HOME_POS first (the arm sits in its home rest)"
    )


def add_still_options(parser: Any) -> None:
    """``--window-s`` and ``--max-spread-deg``: when a pedal press counts as still."""
    parser.add_argument(
        "--window-s",
        type=seconds,
        metavar="S",
        help="still window before a press, seconds (0.25; 0.1 emulated)",
    )
    parser.add_argument(
        "--max-spread-deg",
        type=number("degrees", above=0.0),
        default=0.05,
        metavar="DEG",
        help="largest joint motion allowed in the still window, degrees (0.05)",
    )


def joint_offsets(text: str) -> tuple[float, ...]:
    """``--emulate-offset-deg``'s value: five finite angles in degrees, comma-separated."""
    try:
        angles = tuple(float(v) for v in text.split(","))
    except ValueError:
        angles = ()
    if len(angles) != 5 or not all(math.isfinite(a) for a in angles):
        raise argparse.ArgumentTypeError(
            f"expected five angles in degrees, A,B,C,D,E (one per joint), got {text!r}"
        )
    return angles


@dataclass(frozen=True)
class ArmOptions:
    """Where the arm is: a port, or an emulated paper arm (with its operator's mistakes)."""

    port: str | None = None
    emulate: bool = False
    baud: int = 115200
    emulate_serial: str | None = None
    emulate_mistakes: int = 0
    home: bool = False
    #: Added to each emulated joint reading (degrees): a drifted arm; ``None``: none.
    emulate_offset_deg: tuple[float, ...] | None = None


@dataclass(frozen=True)
class StillOptions:
    """When a press counts as still: the window (``None``: the arm source's default)."""

    window_s: float | None = None
    max_spread_deg: float = 0.05


@dataclass(frozen=True)
class InstallOptions:
    """Whether and where the result is put for the daemon, and which daemon to tell."""

    install: bool = False
    install_to: str | None = None
    config: str | None = None
    reload_pid: int | None = None


@dataclass(frozen=True)
class BenchOptions:
    """What every guided bench command takes."""

    arm: ArmOptions = ArmOptions()
    still: StillOptions = StillOptions()
    seed: int | None = None
    session: str | None = None
    resume: str | None = None
    yes: bool = False
    json: bool = False
    max_distance_error: float = 3.0
    nominal: str | None = None

    @property
    def live(self) -> bool:
        """An arm to collect from (else ``--resume`` evaluates a complete session)."""
        return bool(self.arm.port or self.arm.emulate)


def bench_options(ns: argparse.Namespace) -> BenchOptions:
    """The shared options of a parsed guided command (the command boundary)."""
    return BenchOptions(
        arm=ArmOptions(
            port=ns.port,
            emulate=bool(ns.emulate),
            baud=int(ns.baud),
            emulate_serial=ns.emulate_serial,
            emulate_mistakes=int(ns.emulate_mistakes),
            home=bool(ns.home),
            emulate_offset_deg=getattr(ns, "emulate_offset_deg", None),
        ),
        still=StillOptions(window_s=ns.window_s, max_spread_deg=float(ns.max_spread_deg)),
        seed=ns.seed,
        session=ns.session,
        resume=ns.resume,
        yes=bool(ns.yes),
        json=bool(getattr(ns, "json", False)),
        max_distance_error=float(ns.max_distance_error),
        nominal=ns.nominal,
    )


def install_options(ns: argparse.Namespace) -> InstallOptions:
    return from_namespace(InstallOptions, ns)


def from_namespace(cls: type[T], ns: argparse.Namespace, **given: Any) -> T:
    """Options of type ``cls`` from a parsed namespace: each field the attribute of its name
    (``given`` ones as given). The dataclass's types are the flags' argparse types."""
    values = {f.name: getattr(ns, f.name) for f in fields(cls) if hasattr(ns, f.name)}  # type: ignore[arg-type]
    return cls(**{**values, **given})


# ---------------------------------------------------------------- remembered
@dataclass(frozen=True)
class Remembered:
    """Options that shape a session's outcome, as its header keeps them (``meta.options``).

    A field left ``None`` (or ``False``) was not given. :meth:`over` lays the
    command line over what the session remembers: what is given wins.
    """

    out: str | None = None
    install: bool = False
    install_to: str | None = None
    config: str | None = None
    calibration: str | None = None
    mpe_length: float | None = None
    mpe_spat: float | None = None
    plot: str | None = None
    decision_rule: str | None = None
    #: ``idcmmd check``'s: where its verdict goes, and whether it is the new reference.
    history: str | None = None
    new_reference: bool = False

    def to_json(self) -> dict[str, Any]:
        doc = {f.name: getattr(self, f.name) for f in fields(self)}
        return {k: v for k, v in doc.items() if v is not None and v is not False}

    @classmethod
    def from_json(cls, doc: Any) -> Remembered:
        """What a header's ``meta.options`` says; anything unreadable counts as not given."""
        if not isinstance(doc, dict):
            return cls()
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in doc.items() if k in known and _plain(v)})

    def over(self, remembered: Remembered) -> Remembered:
        """These options where given, else the remembered ones."""
        mine = {f.name: getattr(self, f.name) for f in fields(self)}
        return Remembered(
            **{k: v if v is not None and v is not False else getattr(remembered, k)
               for k, v in mine.items()}
        )  # fmt: skip

    def flags(self) -> Iterator[str]:
        """The command-line flags that give these options again, quoted for a shell."""
        for key, value in self.to_json().items():
            flag = "--" + key.replace("_", "-")
            if value is True:
                yield flag
            else:
                yield f"{flag} {shlex.quote(str(value))}"


def _plain(value: Any) -> bool:
    return isinstance(value, bool | str | int | float)


# ------------------------------------------------------------------ the flows'
@dataclass(frozen=True)
class CalibrateOptions:
    """``idcmmd calibrate``'s guided run (the defaults are the command's)."""

    bench: BenchOptions = BenchOptions()
    install: InstallOptions = InstallOptions()
    locations: int = 18
    validation: int = 3
    repeats: int = 8
    remeasure: str | None = None
    remeasure_articulation: str | None = None
    hole_distance: float | None = None
    bounds: str | None = None
    fixture: str | None = None
    heights: str = "30,80"
    cone_places: int = 6
    cone_held_out: int = 2
    articulations: int = 6
    no_articulation: bool = False
    target_hole_mm: float | None = None
    target_articulation_mm: float | None = None
    out: str | None = None
    no_solve: bool = False
    #: The bench time the plan must fit, minutes (:mod:`.budget` trims the defaults to it).
    bench_minutes: float = 20.0
    #: The design counts the command line gave (the budget never trims those).
    explicit: frozenset[str] = frozenset()


@dataclass(frozen=True)
class VerifyOptions:
    """``idcmmd verify``'s run."""

    bench: BenchOptions = BenchOptions()
    calibration: str | None = None
    config: str | None = None
    test: str = "all"
    locations: int = 15
    places: int = 5
    articulations: int = 5
    hole_distance: float | None = None
    mpe_length: float | None = None
    mpe_spat: float | None = None
    plot: str | None = None
    decision_rule: str | None = None


@dataclass(frozen=True)
class PivotOptions:
    """``idcmmd probe pivot``'s run."""

    bench: BenchOptions = BenchOptions()
    install: InstallOptions = InstallOptions()
    calibration: str | None = None
    out: str = ""
    readings: int = 30
    min_spread: float = 20.0
    max_residual: float = 0.5
