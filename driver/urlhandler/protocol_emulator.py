"""pyserial URL handler ``emulator://``, and the one place emulated arms are built.

``serial.serial_for_url("emulator://?preset=static")`` (and so
``Arm("emulator://")``) starts an :class:`~idcmm.driver.emulator.Emulator` on a
pseudo-terminal and returns a real pyserial port on its slave; closing the port
stops the emulator. Code that must hold the emulator itself (to serve a TCP
port, keep a link, inject faults) calls :func:`emulator_for_url` with the same
URL and gets it unstarted.

Options: ``seed=N`` (motion and faults), ``preset=NAME`` (default ``wander``),
``baud=B`` (the line rate the emulator paces at until the host's port says
otherwise), ``serial=S`` (the serial number it reports: at most 31 Latin-1
bytes, what the SDK's 32-byte buffer holds with its NUL), ``offset_deg=A,B,C,D,E``
(every reading of joints 1–5 that many degrees more: encoder zeros that moved,
the drift an interim check must notice). Unknown options are refused with the
URL form in the message.

A *preset* is a factory ``(seed) -> EmulatedArm``: the joint source and what
the arm's EEPROM holds. The driver ships ``wander`` and ``static``; presets
with a kinematic model (``paper``, ``3dx``) need the calibration layer, which
the driver must not import, so they are found through the
``idcmm.emulator_presets`` entry points (the daemon declares them; a
user's package can declare its own the same way). A caller with a joint
source of its own (an emulated operator that follows prompts) hands it in
as ``arm=``.
"""

from __future__ import annotations

import logging
import math
import urllib.parse
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any

import serial

from ..emulator import (
    DEFAULT_COUNTS_PER_REV,
    Emulator,
    JointSource,
    OffsetSource,
    PacketRecord,
    StaticSource,
    WanderingSource,
    check_identity,
)
from ..params import DH05Block

log = logging.getLogger(__name__)

URL_FORM = "emulator://[?seed=N][&preset=NAME][&baud=B][&serial=S][&offset_deg=A,B,C,D,E]"
#: The entry-point group where other packages declare presets.
PRESET_GROUP = "idcmm.emulator_presets"


@dataclass(frozen=True)
class EmulatedArm:
    """What a preset supplies: the joint source and the arm's EEPROM contents.

    ``identity`` and ``dh05`` left ``None`` are the 3DX's (the emulator's defaults).
    """

    source: JointSource
    identity: Mapping[str, str] | None = None
    dh05: DH05Block | None = None
    counts_per_rev: tuple[int, ...] = DEFAULT_COUNTS_PER_REV


Preset = Callable[[int | None], EmulatedArm]

_PRESETS: dict[str, Preset] = {
    "wander": lambda seed: EmulatedArm(WanderingSource(seed)),
    "static": lambda seed: EmulatedArm(StaticSource()),
}


def _entry_point_presets() -> dict[str, Any]:
    return {ep.name: ep for ep in entry_points(group=PRESET_GROUP)}


def preset_names() -> list[str]:
    """Every preset a URL may name: the registered ones and the entry points."""
    return sorted({*_PRESETS, *_entry_point_presets()})


def preset(name: str) -> Preset:
    """The factory of preset ``name``; ValueError naming the known ones otherwise."""
    factory = _PRESETS.get(name)
    if factory is None:
        ep = _entry_point_presets().get(name)
        if ep is None:
            raise ValueError(
                f"unknown emulator preset {name!r}; known: {', '.join(preset_names())} "
                f"(presets of other packages come from the {PRESET_GROUP!r} entry points: "
                "reinstall the package if one is missing)"
            )
        factory = ep.load()
        _PRESETS[name] = factory
    return factory


@dataclass(frozen=True)
class EmulatorOptions:
    """The options of an ``emulator://`` URL."""

    preset: str = "wander"
    seed: int | None = None
    baud: int = 115200
    serial: str | None = None
    offset_deg: tuple[float, ...] = (0.0,) * 5

    @property
    def offset(self) -> bool:
        """Whether any joint's zero is moved."""
        return any(v != 0.0 for v in self.offset_deg)


def _angles(value: str, url: str) -> tuple[float, ...]:
    try:
        angles = tuple(float(v) for v in value.split(","))
    except ValueError:
        angles = ()
    if len(angles) != 5 or not all(math.isfinite(a) for a in angles):
        raise ValueError(f"offset_deg must be 5 angles in degrees, A,B,C,D,E, in {url!r}")
    return angles


def parse_url(url: str) -> EmulatorOptions:
    """The URL's options; ValueError quoting :data:`URL_FORM` for anything else."""
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != "emulator" or parts.netloc or parts.path not in ("", "/"):
        raise ValueError(f"expected a URL of the form {URL_FORM}, got {url!r}")
    opts: dict[str, Any] = {}
    for key, values in urllib.parse.parse_qs(parts.query, keep_blank_values=True).items():
        value = values[-1]
        if key in ("seed", "baud"):
            if not value.isdigit():
                raise ValueError(f"{key} must be an integer in {url!r} ({URL_FORM})")
            opts[key] = int(value)
        elif key in ("preset", "serial"):
            if not value:
                raise ValueError(f"{key} must not be empty in {url!r} ({URL_FORM})")
            if key == "serial":
                try:
                    check_identity("serial", value)
                except ValueError as exc:
                    raise ValueError(f"{exc} in {url!r} ({URL_FORM})") from None
            opts[key] = value
        elif key == "offset_deg":
            opts[key] = _angles(value, url)
        else:
            raise ValueError(f"unknown option {key!r} in {url!r}; expected {URL_FORM}")
    return EmulatorOptions(**opts)


def emulator_url(
    preset: str = "wander",
    *,
    seed: int | None = None,
    baud: int = 115200,
    serial: str | None = None,
    offset_deg: tuple[float, ...] | None = None,
) -> str:
    """The URL of these options (the inverse of :func:`parse_url`)."""
    query: dict[str, Any] = {"preset": preset, "baud": baud}
    if seed is not None:
        query["seed"] = seed
    if serial is not None:
        query["serial"] = serial
    if offset_deg is not None and any(v != 0.0 for v in offset_deg):
        query["offset_deg"] = ",".join(f"{float(v):g}" for v in offset_deg)
    return "emulator://?" + urllib.parse.urlencode(query)


def emulator_for_url(
    url: str,
    *,
    arm: EmulatedArm | None = None,
    journal: Callable[[PacketRecord], None] | None = None,
    tap: Callable[[str, bytes], None] | None = None,
) -> Emulator:
    """The emulator ``url`` names, not yet serving (``serve_pty()`` / ``serve_tcp()``).

    ``arm`` replaces the preset's source and EEPROM (the URL's other options
    still apply); ``journal`` sees every standard packet written, ``tap`` every
    byte on the line (``">"`` from the host, ``"<"`` from the device).
    """
    opts = parse_url(url)
    if arm is None:
        arm = preset(opts.preset)(opts.seed)
    identity = dict(arm.identity or {})
    if opts.serial is not None:
        identity["serial"] = opts.serial
    source = OffsetSource(arm.source, opts.offset_deg) if opts.offset else arm.source
    return Emulator(
        source,
        identity=identity or None,
        dh05=arm.dh05,
        counts_per_rev=arm.counts_per_rev,
        baudrate=opts.baud,
        seed=opts.seed,
        journal=journal,
        tap=tap,
    )


def serial_class_for_url(url: str) -> tuple[str, type[serial.Serial]]:
    """pyserial's hook: start the emulator, hand back its pty and a closing-aware class."""
    emulator = emulator_for_url(url)
    path = emulator.serve_pty()

    class EmulatedSerial(serial.Serial):
        """The pty's pyserial port; closing it stops the emulator behind it."""

        def close(self) -> None:
            super().close()
            emulator.stop()

    return path, EmulatedSerial


__all__ = [
    "PRESET_GROUP",
    "URL_FORM",
    "EmulatedArm",
    "EmulatorOptions",
    "emulator_for_url",
    "emulator_url",
    "parse_url",
    "preset",
    "preset_names",
]
