"""Calibration files shipped with the package: the paper's nominal and true arms, DAN's 3DX."""

from __future__ import annotations

from pathlib import Path

from idcmm.calibration.files import read_calibration
from idcmm.calibration.model import KinematicModel


def preset_path(name: str) -> Path:
    """Path of a calibration file shipped with the package (``paper-nominal``, ``paper-true``)."""
    path = Path(__file__).with_name(f"{name}.json")
    if not path.exists():
        available = sorted(p.stem for p in path.parent.glob("*.json"))
        raise ValueError(f"no preset named {name!r}; available: {', '.join(available)}")
    return path


def load_preset(name: str) -> KinematicModel:
    """A calibration file shipped with the package, as a model."""
    return read_calibration(preset_path(name))
