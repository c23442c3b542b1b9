"""``fit`` and ``frame define`` with the calibration's uncertainty: each quantity's u and U.

A fit's residuals show the joints' noise and the part's form, but not the
calibration's error, which moves every point of a feature together (and so
a sphere's diameter most of all). With the calibration the points were
captured with, each reported quantity gets its standard uncertainty ``u``,
whole and by part (calibration, ball, joints, form), and the expanded
``U = k·u``, ``k = 2`` (:mod:`idcmm.calibration.features`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from idcmm.calibration.features import K_COVERAGE, Quantity, fit_uncertainty, frame_uncertainty
from idcmm.calibration.fileio import FileFormatError
from idcmm.calibration.geometry import Fit, Frame
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.uncertainty import PointUncertainty
from idcmm.daemon.digitising.framefile import read_frame
from idcmm.daemon.digitising.pointfiles import PointSet
from idcmm.daemon.digitising.readings import file_uncertainty

PART_FRAME = "part frame "
#: What fit and frame say when they are not given the calibration.
NO_CALIBRATION = (
    "no calibration uncertainty: --calibration CAL (the calibration the points were captured "
    "with) gives u and U (k = 2), its part correlated across the points"
)


def moved_mm(comments: dict[str, str]) -> float:
    """The ball radius ``capture --ball-radius`` already moved a file's points by (its header
    comment ``ball_radius_mm: R (…)``); 0 for centres, or a file from anything else."""
    words = comments.get("ball_radius_mm", "").split()
    try:
        return float(words[0]) if words else 0.0
    except ValueError:
        return 0.0


def part_frame_of(points: PointSet) -> Frame | None:
    """The part frame a capture wrote its points in (its ``coordinates`` comment), if any."""
    said = points.comments.get("coordinates", "")
    if not said.startswith(PART_FRAME):
        return None
    name = said[len(PART_FRAME) :]
    try:
        return read_frame(name)[0]
    except FileFormatError as exc:
        raise FileFormatError(
            points.path, [("coordinates", f"in the part frame {name}, which is needed: {exc}")]
        ) from None


def points_budget(
    points: PointSet, model: KinematicModel, *, centres_ball_mm: float = 0.0
) -> PointUncertainty:
    """A point file's points with their budget under ``model`` (see :func:`file_uncertainty`)."""
    return file_uncertainty(
        points,
        model,
        moved_mm=moved_mm(points.comments),
        centres_ball_mm=centres_ball_mm,
        frame=part_frame_of(points),
    )


def fit_budget(
    kind: str,
    fit: Fit,
    points: PointSet,
    model: KinematicModel,
    *,
    ball_radius_mm: float = 0.0,
    inside: bool = False,
) -> list[Quantity]:
    """Each of the fit's quantities with its u by part, the calibration ``model``'s."""
    pu = points_budget(points, model, centres_ball_mm=ball_radius_mm)
    axes = points.axes if kind == "plane" else None
    return fit_uncertainty(kind, fit, pu, ball_radius_mm=ball_radius_mm, inside=inside, axes=axes)


def frame_budget(
    method: str, sets: Sequence[tuple[str, PointSet]], model: KinematicModel
) -> list[Quantity]:
    """A frame's origin and axes with their u by part, from its point files."""
    named = [(name, points_budget(ps, model)) for name, ps in sets]
    axes = sets[0][1].axes if method == "3-2-1" else None
    return frame_uncertainty(method, named, axes)[1]


def budget_json(quantities: list[Quantity], model: KinematicModel) -> dict[str, Any]:
    """The quantities' u, U and parts, with the calibration's digest and ``k``."""
    return {
        "calibration": model.digest(),
        "k": K_COVERAGE,
        **{q.name: q.to_json() for q in quantities},
    }


def fit_report(
    kind: str,
    fit: Fit,
    points: PointSet,
    calibration: str | Path,
    *,
    ball_radius_mm: float = 0.0,
    inside: bool = False,
) -> dict[str, Any]:
    """``fit --calibration``'s budget document; a FileFormatError says why there is none."""
    model = read_model(calibration)
    quantities = fit_budget(kind, fit, points, model, ball_radius_mm=ball_radius_mm, inside=inside)
    return budget_json(quantities, model)


def frame_report(
    method: str, sets: Sequence[tuple[str, PointSet]], calibration: str | Path
) -> dict[str, Any]:
    """``frame define --calibration``'s budget document (origin and axes)."""
    model = read_model(calibration)
    return budget_json(frame_budget(method, sets, model), model)


def _v(values: Any) -> str:
    if isinstance(values, list):
        return "(" + ", ".join(f"{v:.4f}" for v in values) + ")"
    return f"{values:.4f}"


def budget_lines(doc: dict[str, Any]) -> list[str]:
    """The budget as text: each quantity's u, U and its parts."""
    lines = [f"  uncertainty from calibration {doc['calibration']} (U = {doc['k']:g} u):"]
    for name, q in doc.items():
        if not isinstance(q, dict):
            continue
        parts = ", ".join(
            f"{p} {float(np.max(q[p])):.4f}"
            for p in ("calibration", "ball", "joints", "form")
            if p in q
        )
        lines.append(f"    {name:16s} u {_v(q['u'])}  U {_v(q['U'])}")
        lines.append(f"    {'':16s} largest by part: {parts}")
    return lines


def read_model(path: str | Path) -> KinematicModel:
    from idcmm.calibration.files import read_calibration

    return read_calibration(path)
