"""The calibration the daemon serves: the model in force, where it came from, its bytes.

:func:`load_calibration` reads a calibration spec (a file or ``preset:NAME``,
:mod:`idcmm.daemon.calspec`) with the file's stamp, so that the service sees
when the file changes (hot reload); :func:`calibration_from_arm` makes the
arm's own EEPROM model (``calibration = "arm"``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from idcmm.calibration.fileio import FileFormatError
from idcmm.calibration.files import calibration_document, parse_calibration
from idcmm.calibration.model import KinematicModel
from idcmm.daemon.calspec import ARM, parse_spec


@dataclass(frozen=True)
class ServedCalibration:
    """A model in force with where it came from and the exact bytes that were validated."""

    model: KinematicModel
    source: str
    document: bytes
    loaded_t_ns: int
    path: Path | None = None
    stamp: tuple[int, int, int] | None = None  # (mtime_ns, size, inode) when loaded

    @property
    def digest(self) -> str:
        return self.model.digest()


def file_stamp(path: Path) -> tuple[int, int, int] | None:
    """(mtime_ns, size, inode) of ``path``, or None when it cannot be read."""
    try:
        st = path.stat()
    except OSError:
        return None
    return (st.st_mtime_ns, st.st_size, st.st_ino)


def load_calibration(spec: str) -> ServedCalibration:
    """Load ``spec``: a file path or ``preset:NAME``. Raises FileFormatError."""
    path = parse_spec(spec).path()
    stamp = file_stamp(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FileFormatError(path, [("", f"cannot read: {exc.strerror or exc}")]) from exc
    model = parse_calibration(data, path)
    return ServedCalibration(model, spec, data, time.time_ns(), path, stamp)


def calibration_from_arm(info: Any) -> ServedCalibration:
    """The nominal model from the arm's own EEPROM block (``calibration = "arm"``)."""
    from idcmm.calibration.sdk import model_from_dh05

    dh = info.dh05
    if dh is None:
        raise FileFormatError("arm", [("dh05", "the arm sent no DH0.5 parameter block")])
    model = model_from_dh05(dh.alpha_raw, dh.a_mils, dh.d_mils, dh.beta_raw, arm=info.identity())
    doc = json.dumps(calibration_document(model), indent=2).encode()
    return ServedCalibration(model, ARM, doc, time.time_ns())
