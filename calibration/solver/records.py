"""A session's training records, and the names of those the robust screen left out.

:class:`Training` keeps each record's id beside its readings (the location of
a hole pair, the place and articulation of a cone-seat record), so that
:func:`name_outliers` can name every excluded one: what it is, by how many
robust standard deviations it stands out, what it is off by, and the exact
command that measures it again (:func:`remeasure_command`). A wrong hole is
told apart when the session's plan says where each hole was.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from idcmm.calibration.model import INDEX_D
from idcmm.calibration.session import Session
from idcmm.calibration.solver.cost import kinematics
from idcmm.calibration.solver.fit import FitData
from idcmm.calibration.solver.robust import Screen


@dataclass(frozen=True)
class Training:
    """The session's training records, with the ids that name them."""

    locations: NDArray[np.int64]
    q0: NDArray[np.float64]
    q1: NDArray[np.float64]
    #: Per articulation: its place id and articulation id; readings by place.
    art_ids: tuple[tuple[int, int], ...]
    places: dict[int, NDArray[np.float64]]

    def data(self, beta_deg: Sequence[float]) -> FitData:
        return FitData.build(self.q0, self.q1, self.places, beta_deg)

    def inliers(self, found: Screen) -> tuple[NDArray[np.float64], NDArray[np.float64], dict]:
        """The records the screen kept: hole readings and articulations by place (≥ 2 each)."""
        kept: dict[int, list[NDArray[np.float64]]] = {}
        rows = [q for q in self.places.values()]
        flat = np.vstack(rows) if rows else np.zeros((0, 5))
        for (place, _), row, ok in zip(self.art_ids, flat, found.arts_in, strict=True):
            if ok:
                kept.setdefault(place, []).append(row)
        spat = {p: np.array(v) for p, v in kept.items() if len(v) >= 2}
        return self.q0[found.holes_in], self.q1[found.holes_in], spat


def remeasure_command(
    session: Session, *, location: int | None = None, art: tuple[int, int] | None = None
) -> str:
    """The command that measures one record again, resuming the session it came from."""
    arm = "--emulate" if session.header.meta.get("emulated") else "--port URL"
    base = f"idcmmd calibrate {arm} --resume {session.path}"
    if art is not None:
        return f"{base} --remeasure-articulation {art[0]}:{art[1]}"
    return f"{base} --remeasure {location}"


def _planned_holes(meta: Mapping[str, Any]) -> dict[int, NDArray[np.float64]]:
    """Where the plan in the session header put each location's two holes (mm), if it says."""
    try:
        if "plan" in meta:
            return {
                int(d["location"]): np.array(d["holes_mm"], float)
                for d in meta["plan"]["locations"]
            }
        return {j: np.array(p["holes_mm"], float) for j, p in enumerate(meta.get("placements", ()))}
    except (KeyError, TypeError, ValueError):
        return {}


def _wrong_hole(
    tips: NDArray[np.float64], planned: NDArray[np.float64] | None, d_mm: float
) -> int | None:
    """Which insertion of a pair went into the other hole, when the plan tells: both tips at
    one planned hole, so the insertion planned for the other is the wrong one."""
    if planned is None or planned.shape != (2, 3):
        return None
    dist = np.linalg.norm(tips[:, None, :] - planned[None, :, :], axis=2)  # (insertion, hole)
    for wrong in (0, 1):
        right = 1 - wrong
        if dist[wrong, wrong] > d_mm / 2 and dist[wrong, right] < d_mm / 4 > dist[right, right]:
            return wrong
    return None


def name_outliers(
    session: Session, training: Training, found: Screen, data: FitData, beta_deg: Sequence[float]
) -> list[dict[str, Any]]:
    """Every excluded record, named, with its score, what it is off by, and the command."""
    out: list[dict[str, Any]] = []
    terms = data.holes.terms(found.x)
    planned = _planned_holes(session.header.meta)
    d_mm = float(found.x[INDEX_D])
    for k in np.flatnonzero(~found.holes_in):
        loc = int(training.locations[k])
        item: dict[str, Any] = {"kind": "hole pair", "location": loc}
        p, _, _, _ = kinematics(
            found.x, np.stack((data.holes.q0[k], data.holes.q1[k])), beta_deg, derivatives=False
        )
        hole = _wrong_hole(p, planned.get(loc), d_mm)
        if hole is not None:
            item["hole"] = hole
        what = f"location {loc}" + (f" (hole {hole})" if hole is not None else "")
        item.update(
            record=what,
            score=found.sigma(float(found.hole_scores[k])),
            distance_residual_mm=float(terms[k, 0]),
            distance_residual_sigma=found.sigma(float(found.hole_scores[k])),
            excluded=True,
            message=f"re-measure {what}",
            command=remeasure_command(session, location=loc),
        )
        out.append(item)
    if data.arts is not None:
        p, _, _, _ = kinematics(found.x, data.arts.q, beta_deg, derivatives=False)
        for k in np.flatnonzero(~found.arts_in):
            place, art = training.art_ids[k]
            mine = (data.arts.place == data.arts.place[k]) & found.arts_in
            off = float(np.linalg.norm(p[k] - p[mine].mean(axis=0))) if mine.any() else math.inf
            out.append(
                {
                    "kind": "articulation",
                    "place": place,
                    "articulation": art,
                    "record": f"cone-seat place {place}, articulation {art}",
                    "score": found.sigma(float(found.art_scores[k])),
                    "tip_deviation_mm": off,
                    "excluded": True,
                    "message": f"re-measure cone-seat place {place}, articulation {art}",
                    "command": remeasure_command(session, art=(place, art)),
                }
            )
    return out
