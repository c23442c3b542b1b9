"""The calibration a command is told to use: ``arm``, ``preset:NAME`` or a file's path.

One parser for the spec every command and the daemon's settings take
(``--calibration``, ``calibration =`` in idcmmd.toml, a status message's
``calibration.source``), so that what ``arm`` or ``preset:`` means is decided
in one place:

* ``arm``: the arm's own nominal model from its EEPROM (uncalibrated);
* ``preset:NAME``: a calibration file shipped with the package;
* anything else: the path of a calibration file.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING

from idcmm.calibration.fileio import FileFormatError

if TYPE_CHECKING:
    from idcmm.calibration.model import KinematicModel

ARM = "arm"
PRESET_PREFIX = "preset:"


class SpecKind(StrEnum):
    ARM = "arm"  # the arm's own EEPROM model, read at connection
    PRESET = "preset"  # a shipped calibration file
    FILE = "file"  # a calibration file on disk


@dataclass(frozen=True, slots=True)
class CalibrationSpec:
    """A parsed spec: its kind and, for a preset or a file, the preset's name or the path."""

    kind: SpecKind
    name: str = ""

    def __str__(self) -> str:
        if self.kind is SpecKind.ARM:
            return ARM
        return PRESET_PREFIX + self.name if self.kind is SpecKind.PRESET else self.name

    @property
    def is_file(self) -> bool:
        return self.kind is SpecKind.FILE

    def path(self) -> Path:
        """The file the spec names (a preset's shipped file); FileFormatError for an unknown
        preset, ValueError for ``arm`` (which has no file)."""
        if self.kind is SpecKind.ARM:
            raise ValueError("the calibration 'arm' is the arm's own EEPROM model, not a file")
        if self.kind is SpecKind.FILE:
            return Path(self.name)
        from idcmm.calibration.presets import preset_path

        try:
            return preset_path(self.name)
        except ValueError as exc:
            raise FileFormatError(str(self), [("calibration", str(exc))]) from None

    def load(self) -> KinematicModel:
        """The model of a preset or a file (FileFormatError when refused)."""
        from idcmm.calibration.files import read_calibration

        return read_calibration(self.path())


def parse_spec(text: str) -> CalibrationSpec:
    """``text`` as a :class:`CalibrationSpec` (``arm``, ``preset:NAME`` or a path)."""
    if text == ARM:
        return CalibrationSpec(SpecKind.ARM)
    if text.startswith(PRESET_PREFIX):
        return CalibrationSpec(SpecKind.PRESET, text.removeprefix(PRESET_PREFIX))
    return CalibrationSpec(SpecKind.FILE, text)


def is_arm(text: str | None) -> bool:
    """Whether a spec (None: none given) names the arm's own EEPROM model."""
    return text is not None and parse_spec(text).kind is SpecKind.ARM


def file_of(text: str | None) -> Path | None:
    """The calibration file a spec names, or None for none, ``arm`` or a preset."""
    if text is None:
        return None
    spec = parse_spec(text)
    return Path(spec.name) if spec.is_file else None
