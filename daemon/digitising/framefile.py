"""The part-frame file (``idcmm-frame/1``): validated on load, written atomically.

``matrix`` is the 4×4 transform from base-frame mm to part-frame mm
(``p_part = M · [p_base, 1]``); its rotation must be orthonormal and
right-handed and its last row ``0 0 0 1``, so a hand-edited or damaged file
is refused rather than silently distorting every coordinate. The file also
keeps how the frame was made: the method, the fits' residuals, the digest
of the calibration the points were taken with, the points themselves and,
when made with the calibration's covariance, the origin's and axes'
uncertainties (``uncertainty``: each one's ``u``, ``U`` and parts).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from idcmm.calibration.fileio import FileFormatError, atomic_write_text, problems_from
from idcmm.calibration.geometry import Frame

FRAME_FORMAT = "idcmm-frame/1"
#: How far from orthonormal a stored rotation may be (rounding in a text file).
ORTHONORMAL_TOL = 1e-6

Vec3 = list[float]


class FeatureDoc(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    n: int = Field(ge=1)
    rms_mm: float | None = None
    form_mm: float | None = None


class FrameDoc(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    format: Literal["idcmm-frame/1"]
    method: Literal["3-2-1", "3-point"]
    matrix: list[list[float]] = Field(min_length=4, max_length=4)
    origin_mm: Vec3 = Field(min_length=3, max_length=3, description="part origin, base frame")
    calibration: str | None = Field(description="digest of the calibration the points came from")
    created_t_ns: int
    residuals: dict[str, FeatureDoc] = Field(default_factory=dict)
    points: dict[str, list[Vec3]] = Field(default_factory=dict)
    uncertainty: dict[str, Any] | None = Field(
        None, description="the origin's and axes' u and U (k = 2), from frame define --calibration"
    )

    @field_validator("matrix")
    @classmethod
    def _rigid(cls, m: list[list[float]]) -> list[list[float]]:
        if any(len(row) != 4 for row in m):
            raise ValueError("must be 4 rows of 4 numbers")
        a = np.array(m)
        if not np.allclose(a[3], [0, 0, 0, 1], atol=0):
            raise ValueError("the last row must be 0 0 0 1")
        r = a[:3, :3]
        if np.abs(r @ r.T - np.eye(3)).max() > ORTHONORMAL_TOL or np.linalg.det(r) < 0:
            raise ValueError("the rotation part must be orthonormal and right-handed")
        return m


def frame_document(
    frame: Frame,
    method: str,
    *,
    calibration: str | None,
    points: dict[str, Any],
    uncertainty: dict[str, Any] | None = None,
) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "format": FRAME_FORMAT,
        "method": method,
        "matrix": frame.matrix.tolist(),
        "origin_mm": frame.origin_mm.tolist(),
        "calibration": calibration,
        "created_t_ns": time.time_ns(),
        "residuals": {
            name: {"n": fit.n, "rms_mm": fit.rms_mm, "form_mm": fit.form_mm}
            for name, fit in frame.fits.items()
        },
        "points": {name: np.asarray(p).tolist() for name, p in points.items()},
    }
    if uncertainty is not None:
        doc["uncertainty"] = uncertainty
    FrameDoc.model_validate(doc)  # never write a file we would refuse to read
    return doc


def write_frame(path: str | Path, doc: dict[str, Any]) -> None:
    atomic_write_text(path, json.dumps(doc, indent=2, allow_nan=False) + "\n")


def read_frame(path: str | Path) -> tuple[Frame, FrameDoc]:
    """Load and validate a frame file; a bad one is a FileFormatError naming the field."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise FileFormatError(path, [("", f"cannot read: {exc.strerror or exc}")]) from None
    try:
        doc = FrameDoc.model_validate_json(data)
    except ValidationError as exc:
        raise FileFormatError(path, problems_from(exc)) from None
    return Frame(np.array(doc.matrix, dtype=np.float64)), doc
