"""The calibration file (``idcmm-calibration/1``): schema, validation, atomic write.

A calibration file decides every coordinate the instrument reports, so it is
validated strictly on load (pydantic, unknown fields refused, non-finite
numbers refused) and written atomically (temporary file in the same folder,
fsync, rename, fsync of the folder): a crash leaves the old or the new file,
never half of one. A bad file is refused with :class:`FileFormatError`, whose
message names the file, the field path and what was expected.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from idcmm.calibration.fileio import (
    FileFormatError,
    atomic_write_text,
    declared_format,
    problems_from,
)

if TYPE_CHECKING:
    from idcmm.calibration.model import KinematicModel

CALIBRATION_FORMAT = "idcmm-calibration/1"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


class JointDoc(_Strict):
    """One joint: DH constants of Eq. 1 and the reading correction of Eq. 11."""

    a_mm: float
    alpha_deg: float
    d_mm: float
    offset_deg: float = Field(0.0, description="e_i of Eq. 11, degrees")
    scale: float = Field(1.0, gt=0.0, description="f_i of Eq. 11, dimensionless")
    beta_deg: float = Field(0.0, description="rotation about the joint's y axis after Eq. 1")


class FixtureDoc(_Strict):
    hole_distance_mm: float = Field(gt=0.0, description="D, distance between the two holes")


class ArmDoc(BaseModel):
    """Who the calibration belongs to; extra identity strings are kept."""

    model_config = ConfigDict(extra="allow", frozen=True)
    product: str | None = None
    model: str | None = None
    serial: str | None = None


class CovarianceDoc(_Strict):
    """What the calibration knows of its own error (optional; a file without it is valid)."""

    parameters: list[str] = Field(description="the free parameters, in the matrix's order")
    matrix: list[list[float]] = Field(description="their covariance, the file's units squared")
    held: dict[str, str] = Field(description="every other parameter, with why it was held")
    noise: dict[str, Any] = Field(description="the joint noise model and seating it solved with")


class CalibrationDoc(_Strict):
    format: Literal["idcmm-calibration/1"]
    joints: list[JointDoc] = Field(min_length=5, max_length=5)
    tip_mm: list[float] = Field(min_length=3, max_length=3)
    fixture: FixtureDoc
    arm: ArmDoc | None = None
    provenance: dict[str, Any] | None = None
    covariance: CovarianceDoc | None = None

    @field_validator("provenance")
    @classmethod
    def _json_only(cls, v: dict[str, Any] | None) -> dict[str, Any] | None:
        if v is not None:
            json.dumps(v, allow_nan=False)
        return v


def calibration_document(model: KinematicModel) -> dict[str, Any]:
    """The JSON document of a model, in the file's field order."""
    doc: dict[str, Any] = {
        "format": CALIBRATION_FORMAT,
        "joints": [],
        "tip_mm": list(model.tip_mm),
        "fixture": {"hole_distance_mm": model.hole_distance_mm},
    }
    for j in model.joints:
        jd = {
            "a_mm": j.a_mm,
            "alpha_deg": j.alpha_deg,
            "d_mm": j.d_mm,
            "offset_deg": j.offset_deg,
            "scale": j.scale,
        }
        if j.beta_deg != 0.0:
            jd["beta_deg"] = j.beta_deg
        doc["joints"].append(jd)
    if model.arm:
        doc["arm"] = dict(model.arm)
    if model.provenance:
        doc["provenance"] = model.provenance
    if model.covariance is not None:
        doc["covariance"] = model.covariance.to_json()
    return doc


def model_from_document(doc: CalibrationDoc) -> KinematicModel:
    """The model of a validated document; ``ValueError`` for a covariance that does not hold."""
    from idcmm.calibration.model import Joint, KinematicModel
    from idcmm.calibration.uncertainty import CalibrationCovariance

    cov = None
    if doc.covariance is not None:
        cov = CalibrationCovariance.from_json(doc.covariance.model_dump())
    return KinematicModel(
        joints=tuple(Joint(**j.model_dump()) for j in doc.joints),
        tip_mm=(doc.tip_mm[0], doc.tip_mm[1], doc.tip_mm[2]),
        hole_distance_mm=doc.fixture.hole_distance_mm,
        arm=doc.arm.model_dump(exclude_none=True) if doc.arm else None,
        provenance=doc.provenance,
        covariance=cov,
    )


def parse_calibration(text: str | bytes, source: str | Path = "<calibration>") -> KinematicModel:
    """Validate a calibration document given as JSON text."""
    try:
        doc = CalibrationDoc.model_validate_json(text)
    except ValidationError as exc:
        declared = declared_format(text)
        if declared is not None and declared != CALIBRATION_FORMAT:  # a frame, a session …
            expected = f"expected a calibration ({CALIBRATION_FORMAT})"
            raise FileFormatError(
                source, [("format", f"this is an {declared} file, {expected}")]
            ) from None
        raise FileFormatError(source, problems_from(exc)) from None
    except ValueError as exc:  # provenance that is not plain JSON
        raise FileFormatError(source, [("provenance", str(exc))]) from None
    try:
        return model_from_document(doc)
    except ValueError as exc:  # a covariance or noise model that does not hold together
        raise FileFormatError(source, [("covariance", str(exc))]) from None


def read_calibration(path: str | Path) -> KinematicModel:
    """Read and validate an ``idcmm-calibration/1`` file."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise FileFormatError(path, [("", f"cannot read: {exc.strerror or exc}")]) from exc
    return parse_calibration(data, path)


def write_calibration(model: KinematicModel, path: str | Path) -> None:
    """Write ``model`` to ``path`` atomically; the document is validated first."""
    doc = calibration_document(model)
    text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    parse_calibration(text, path)  # never write a file we would refuse to read
    atomic_write_text(path, text)
