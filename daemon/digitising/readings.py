"""Captured joint readings, and the points re-made from them with another calibration.

A capture keeps each point's mean joint readings (:mod:`.pointfiles`), so a
recalibration need not mean measuring again: ``idcmmd reprocess`` reads the
readings back (a capture's ``.csv`` or ``.jsonl``, or any CSV with
``j1_deg … j5_deg`` columns), runs them through the new calibration's
kinematics and gives each point its uncertainty
(:func:`idcmm.calibration.uncertainty.point_uncertainty`: the calibration's
covariance, the joint noise it was solved with, the point's own scatter
over its samples and the ball). A calibration without a covariance still
gives the points, each with the note why it has no uncertainty.

A reading that cannot be one (not a number, not finite, far outside a turn)
is refused with the file, the line and the column.

``fit`` and ``frame define`` take the same readings with the calibration the
points were captured with (:func:`file_uncertainty`): the points' budget
with the calibration's part kept as a factor, so that it stays correlated
across the points of a fit (:mod:`idcmm.calibration.features`). The file's
own points must then be that calibration's, at their readings; a file made
with another is refused rather than given an uncertainty that is not its own.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from idcmm.calibration.fileio import FileFormatError
from idcmm.calibration.geometry import Frame
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.uncertainty import (
    BALL_FORM_MM,
    NO_COVARIANCE,
    PointUncertainty,
    point_uncertainty,
)
from idcmm.daemon.digitising.pointfiles import JOINT_COLUMNS, CapturedPoint, PointSet

Array = NDArray[np.float64]

#: The formats whose points carry their joint readings in a form read back.
READ_FORMATS = (".csv", ".jsonl")
#: How far a file's point may lie from its re-made one (mm): the files' 4 decimals, and more.
SAME_POINT_MM = 0.005
#: A joint reading outside this range (degrees) is not one (a reading lies in [0, 360)).
READING_RANGE_DEG = (-360.0, 720.0)


@dataclass
class Readings:
    """Each point's mean joint readings (N, 5), its scatter and samples, and what it was."""

    path: Path
    joint_deg: Array
    scatter_mm: Array  # (N,) the 3-D scatter of the point's samples (0 when not known)
    samples: NDArray[np.int64]  # (N,) how many samples each reading averages
    meta: list[tuple[int, int, str, str]]  # each point's (n, t_ns, kind, pedal)
    comments: dict[str, str] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(self.joint_deg.shape[0])


# ------------------------------------------------------------------- reading
def _number(path: Path, line: int, name: str, value: Any) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise FileFormatError(
            path, [(name, f"expected a number, got {value!r}")], line=line
        ) from None
    if not math.isfinite(x):
        raise FileFormatError(path, [(name, f"expected a finite number, got {value!r}")], line=line)
    return x


def _joint(path: Path, line: int, name: str, value: Any) -> float:
    if value is None or value == "":
        raise FileFormatError(
            path, [(name, "empty: the point was captured without its joint readings")], line=line
        )
    x = _number(path, line, name, value)
    lo, hi = READING_RANGE_DEG
    if not lo <= x <= hi:
        raise FileFormatError(
            path,
            [(name, f"{value!r} is not a joint reading in degrees ({lo:g} to {hi:g})")],
            line=line,
        )
    return x


def _count(path: Path, line: int, name: str, value: Any, minimum: int) -> int:
    x = _number(path, line, name, value)
    if x != int(x) or x < minimum:
        raise FileFormatError(
            path, [(name, f"expected a whole number ≥ {minimum}, got {value!r}")], line=line
        )
    return int(x)


@dataclass
class _Rows:
    path: Path
    joints: list[list[float]] = field(default_factory=list)
    scatter: list[float] = field(default_factory=list)
    samples: list[int] = field(default_factory=list)
    meta: list[tuple[int, int, str, str]] = field(default_factory=list)

    def add(
        self, line: int, get: Callable[[str], Any], joints: list[Any], names: list[str]
    ) -> None:
        p = self.path
        self.joints.append([_joint(p, line, n, v) for n, v in zip(names, joints, strict=True)])
        std = get("std_mm")
        scatter = 0.0 if std in (None, "") else _number(p, line, "std_mm", std)
        if scatter < 0:
            raise FileFormatError(p, [("std_mm", f"must not be negative, got {std!r}")], line=line)
        self.scatter.append(scatter)
        k = get("samples")
        self.samples.append(1 if k in (None, "") else _count(p, line, "samples", k, 1))
        n, t = get("n"), get("t_ns")
        number = len(self.meta) + 1 if n in (None, "") else _count(p, line, "n", n, 0)
        t_ns = 0 if t in (None, "") else _count(p, line, "t_ns", t, 0)
        self.meta.append((number, t_ns, str(get("kind") or "reading"), str(get("pedal") or "")))


def _read_csv(path: Path, text: str, rows: _Rows, comments: dict[str, str]) -> None:
    lines = text.splitlines()
    start = 0
    while start < len(lines) and (lines[start].startswith("#") or not lines[start].strip()):
        key, sep, value = lines[start].lstrip("# ").partition(":")
        if sep:
            comments[key.strip()] = value.strip()
        start += 1
    reader = csv.DictReader(lines[start:])
    fields = reader.fieldnames or []
    missing = [c for c in JOINT_COLUMNS if c not in fields]
    if missing:
        raise FileFormatError(
            path,
            [
                (
                    "header",
                    f"needs the joint readings' columns {', '.join(JOINT_COLUMNS)} (missing "
                    f"{', '.join(missing)}): a capture made before idcmm kept them cannot "
                    "be re-processed",
                )
            ],
            line=start + 1,
        )
    for i, row in enumerate(reader, start=start + 2):
        rows.add(i, row.get, [row[c] for c in JOINT_COLUMNS], list(JOINT_COLUMNS))


def _read_jsonl(path: Path, text: str, rows: _Rows, comments: dict[str, str]) -> None:
    for i, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            doc = json.loads(line)
        except ValueError as exc:
            raise FileFormatError(path, [("", f"not JSON: {exc}")], line=i) from None
        if not isinstance(doc, dict):
            raise FileFormatError(path, [("", "expected a JSON object")], line=i)
        if "idcmm_points" in doc:
            comments.update({k: str(v) for k, v in doc.items() if k != "idcmm_points"})
            continue
        q = doc.get("joint_deg")
        if q is None:
            raise FileFormatError(
                path, [("joint_deg", "missing: the point was captured without its joint readings")],
                line=i,
            )  # fmt: skip
        if not isinstance(q, list) or len(q) != len(JOINT_COLUMNS):
            raise FileFormatError(path, [("joint_deg", f"expected 5 numbers, got {q!r}")], line=i)
        rows.add(i, doc.get, q, [f"joint_deg[{k}]" for k in range(len(q))])


def read_readings(path: str | Path) -> Readings:
    """The joint readings of a capture (.csv, .jsonl); a bad file is a FileFormatError."""
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in READ_FORMATS:
        raise FileFormatError(
            p,
            [
                (
                    "",
                    f"joint readings are read from {' or '.join(READ_FORMATS)} captures (a .ply or "
                    ".xyz keeps them for the record only)",
                )
            ],
        )
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise FileFormatError(p, [("", f"cannot read: {exc.strerror or exc}")]) from None
    except UnicodeDecodeError:
        raise FileFormatError(p, [("", "not a UTF-8 text file")]) from None
    rows, comments = _Rows(p), dict[str, str]()
    (_read_csv if ext == ".csv" else _read_jsonl)(p, text, rows, comments)
    if not rows.joints:
        raise FileFormatError(p, [("", "holds no points")])
    return Readings(
        p,
        np.array(rows.joints, dtype=np.float64),
        np.array(rows.scatter, dtype=np.float64),
        np.array(rows.samples, dtype=np.int64),
        rows.meta,
        comments,
    )


# -------------------------------------------------------------- re-processing
def reprocess(
    readings: Readings,
    model: KinematicModel,
    *,
    frame: Frame | None = None,
    ball_radius_mm: float = 0.0,
) -> list[CapturedPoint]:
    """The points of ``readings`` under ``model``, with their uncertainty where it has one.

    With ``ball_radius_mm`` each point is the ball's contact (moved along the
    stylus from the ball's centre); with ``frame`` in part coordinates, the
    covariance rotated with it.
    """
    q = readings.joint_deg
    cov = model.covariance
    u_mm: Array | None = None
    covs: Array | None = None
    if cov is not None:
        pu = point_uncertainty(
            model,
            cov,
            q,
            samples=readings.samples,
            scatter_mm=readings.scatter_mm,
            ball_radius_mm=ball_radius_mm,
        )
        if frame is not None:
            pu = pu.transformed(frame.rotation, frame.matrix[:3, 3])
        points, axes, covs, u_mm = pu.points_mm, pu.stylus, pu.covariance, pu.u_mm
    else:
        tip, axes = model.tip_and_stylus(q)
        points = tip + ball_radius_mm * axes
        if frame is not None:
            points, axes = frame.apply(points), frame.apply_direction(axes)
    out = []
    for i, (n, t_ns, kind, pedal) in enumerate(readings.meta):
        out.append(
            CapturedPoint(
                n,
                t_ns,
                kind,
                pedal,
                _t3(points[i]),
                _t3(axes[i]),
                float(readings.scatter_mm[i]),
                int(readings.samples[i]),
                joint_deg=tuple(float(v) for v in q[i]),
                u_mm=None if u_mm is None else _t3(u_mm[i]),
                cov_mm2=None if covs is None else tuple(_t3(r) for r in covs[i]),
                u_note=NO_COVARIANCE if cov is None else None,
            )
        )
    return out


def file_uncertainty(
    points: PointSet,
    model: KinematicModel,
    *,
    moved_mm: float = 0.0,
    centres_ball_mm: float = 0.0,
    frame: Frame | None = None,
) -> PointUncertainty:
    """The budget of a point file's points, as they stand in it, under ``model``'s covariance.

    ``moved_mm`` is the ball radius capture already moved the points by (its
    header's ``ball_radius_mm``), ``frame`` the part frame it wrote them in;
    ``centres_ball_mm`` the ball the fit takes off centres (its radius's
    uncertainty then adds along the stylus, as a contact's does). A
    FileFormatError says why there is none: no covariance, no readings, or
    points that are not ``model``'s at their readings.
    """
    if model.covariance is None:
        raise FileFormatError(points.path, [("", NO_COVARIANCE)])
    readings = read_readings(points.path)
    if readings.n != len(points.xyz_mm):
        raise FileFormatError(points.path, [("", "its readings and its points do not pair up")])
    pu = point_uncertainty(
        model,
        model.covariance,
        readings.joint_deg,
        samples=readings.samples,
        scatter_mm=readings.scatter_mm,
        ball_radius_mm=moved_mm,
    )
    if centres_ball_mm > 0 and moved_mm == 0:
        pu = replace(pu, ball_factor=(BALL_FORM_MM * pu.stylus)[:, :, None])
    if frame is not None:
        pu = pu.transformed(frame.rotation, frame.matrix[:3, 3])
    gap = np.linalg.norm(pu.points_mm - points.xyz_mm, axis=1)
    worst = int(np.argmax(gap))
    if gap[worst] > SAME_POINT_MM:
        raise FileFormatError(
            points.path,
            [
                (
                    "",
                    f"point {readings.meta[worst][0]} lies {gap[worst]:.4f} mm from where the "
                    f"calibration {model.digest()} puts its joint readings: the points were "
                    "captured with another calibration (or frame); give that one, or re-make "
                    "them with idcmmd reprocess first",
                )
            ],
        )
    return replace(pu, points_mm=np.asarray(points.xyz_mm, dtype=np.float64))


def _t3(v: Array) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))
