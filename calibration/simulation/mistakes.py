"""An operator's mistakes, planted in a recorded session: to show the solver finds each one.

Three kinds, each moving the true tip by a known amount while the stylus keeps
its direction (the readings come from the true arm, so the mistake is
physical, not a number edited in):

* :attr:`MistakeKind.WRONG_HOLE` — an insertion taken in the pair's other hole
  (the tip moved by the hole distance, about 40 mm);
* :attr:`MistakeKind.MIS_SEAT` — an insertion whose ball rests on the hole's
  rim: the tip ``mis_seat_mm`` off the hole centre along the line between the
  two holes, toward or away from the other hole at random;
* :attr:`MistakeKind.LIFTED_BALL` — an articulation with the ball lifted out
  of the cone seat by ``lift_mm`` (straight up: the seat's axis is vertical).

:func:`plant_mistakes` writes the session with the mistakes in it;
:func:`without_mistakes` the same session with those records left out (a hole
pair goes whole), which is the best any exclusion can do.
:func:`rewrite_session` is the record-by-record copy both use.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from idcmm.calibration.model import N_JOINTS, KinematicModel
from idcmm.calibration.session import Session, SessionWriter, read_session

#: An edit of one record's readings: (location or place, hole or articulation, readings).
Edit = Callable[[int, int, NDArray[np.float64]], NDArray[np.float64]]
#: Finite-difference step (deg) of the readings' Jacobian.
_STEP_DEG = 1e-5


class MistakeKind(enum.Enum):
    WRONG_HOLE = "wrong hole"
    MIS_SEAT = "mis-seated insertion"
    LIFTED_BALL = "ball lifted out of the cone seat"


@dataclass(frozen=True)
class Mistake:
    """One planted mistake: what, which record, and how far it moved the true tip (mm)."""

    kind: MistakeKind
    #: The location (hole pairs) or cone-seat place (articulations).
    where: int
    #: The hole (0 or 1) or the articulation.
    which: int
    shift_mm: float

    @property
    def is_articulation(self) -> bool:
        return self.kind is MistakeKind.LIFTED_BALL


def displaced_readings(
    model: KinematicModel, joint_deg: ArrayLike, shift_mm: ArrayLike, *, iterations: int = 8
) -> NDArray[np.float64]:
    """Readings (N, 5) that put ``model``'s tip ``shift_mm`` (N, 3) away, the stylus axis kept.

    Newton's method on the five readings for the three tip coordinates and the
    axis (a unit vector, two conditions), from ``joint_deg``; the Jacobian by
    central differences.
    """
    q = np.array(np.atleast_2d(joint_deg), dtype=np.float64)
    p0, z0 = model.tip_and_axis(q)
    target = np.concatenate((p0 + np.atleast_2d(shift_mm), z0), axis=1)
    for _ in range(iterations):
        p, z = model.tip_and_axis(q)
        r = target - np.concatenate((p, z), axis=1)
        jac = np.empty((q.shape[0], 6, N_JOINTS))
        for j in range(N_JOINTS):
            dq = np.zeros(N_JOINTS)
            dq[j] = _STEP_DEG
            pa, za = model.tip_and_axis(q + dq)
            pb, zb = model.tip_and_axis(q - dq)
            jac[:, :, j] = np.concatenate((pa - pb, za - zb), axis=1) / (2 * _STEP_DEG)
        q = q + np.einsum("nij,nj->ni", np.linalg.pinv(jac), r)
    return np.mod(q, 360.0)


def rewrite_session(
    src: Session,
    path: Path,
    *,
    insertion: Edit | None = None,
    spat: Edit | None = None,
    drop: Collection[tuple[int, int]] = (),
    drop_spat: Collection[tuple[int, int]] = (),
    repeats: bool = True,
    max_repeats: int | None = None,
    articulations: bool = True,
) -> Session:
    """Rewrite ``src`` at ``path`` (its header's fixture, arm, meta and counts per revolution),
    editing or dropping insertions (location, hole) and articulations (place, articulation),
    keeping only the first ``max_repeats`` repeats of each hole, or leaving out the repeats
    or every articulation."""
    fx, head = src.header.fixture, src.header
    with SessionWriter.create(
        path,
        hole_distance_mm=fx.hole_distance_mm,
        bounds_mm=fx.bounds_mm,
        arm=head.arm,
        meta=head.meta,
        counts_per_rev=head.counts_per_rev,
    ) as w:
        for (loc, hole), rec in sorted(src.insertions.items()):
            if (loc, hole) in drop:
                continue
            q = np.array(rec.joint_deg)
            w.insertion(
                location=loc,
                hole=hole,
                joint_deg=insertion(loc, hole, q) if insertion is not None else q,
                joint_std_deg=rec.joint_std_deg,
                samples=rec.samples,
                validation=rec.validation,
            )
        taken = {0: 0, 1: 0}
        for r in src.repeats if repeats else ():
            taken[r.hole] += 1
            if max_repeats is not None and taken[r.hole] > max_repeats:
                continue
            w.insertion(
                location=r.location,
                hole=r.hole,
                joint_deg=r.joint_deg,
                joint_std_deg=r.joint_std_deg,
                samples=r.samples,
                kind="repeat",
            )
        for (place, art), s in sorted(src.spat.items()) if articulations else ():
            if (place, art) in drop_spat:
                continue
            q = np.array(s.joint_deg)
            w.spat(
                place=place,
                articulation=art,
                joint_deg=spat(place, art, q) if spat is not None else q,
                joint_std_deg=s.joint_std_deg,
                samples=s.samples,
            )
    return read_session(path)


def choose_mistakes(
    session: Session,
    truth: KinematicModel,
    rng: np.random.Generator,
    *,
    wrong_holes: int = 1,
    mis_seats: int = 3,
    lifted: int = 1,
    mis_seat_mm: float = 0.5,
    lift_mm: float = 0.4,
) -> list[Mistake]:
    """Distinct training records to spoil: hole pairs at distinct locations, articulations
    at distinct training places (never a place the session holds out)."""
    locations = session.complete_locations(validation=False)
    n_pairs = wrong_holes + mis_seats
    if n_pairs > len(locations):
        raise ValueError(f"{n_pairs} spoilt locations asked, the session has {len(locations)}")
    chosen = [int(v) for v in rng.choice(locations, size=n_pairs, replace=False)]
    out: list[Mistake] = []
    for k, loc in enumerate(chosen):
        hole = int(rng.integers(2))
        if k < wrong_holes:
            q = np.array([session.insertions[(loc, h)].joint_deg for h in (0, 1)])
            p, _ = truth.tip_and_axis(q)
            out.append(
                Mistake(MistakeKind.WRONG_HOLE, loc, hole, float(np.linalg.norm(p[0] - p[1])))
            )
        else:
            out.append(Mistake(MistakeKind.MIS_SEAT, loc, hole, mis_seat_mm))
    held = {int(p) for p in session.header.meta.get("held_out_places", ())}
    places = sorted({p for p, _ in session.spat} - held)
    if lifted > len(places):
        raise ValueError(f"{lifted} lifted balls asked, the session has {len(places)} places")
    for place in (int(v) for v in rng.choice(places, size=lifted, replace=False)):
        arts = sorted(a for p, a in session.spat if p == place)
        out.append(Mistake(MistakeKind.LIFTED_BALL, place, int(rng.choice(arts)), lift_mm))
    return out


def _shift(
    session: Session, truth: KinematicModel, m: Mistake, rng: np.random.Generator
) -> NDArray[np.float64]:
    """Where mistake ``m`` moves the true tip (mm)."""
    if m.kind is MistakeKind.LIFTED_BALL:
        return np.array([0.0, 0.0, m.shift_mm])
    q = np.array([session.insertions[(m.where, h)].joint_deg for h in (0, 1)])
    p, _ = truth.tip_and_axis(q)
    toward_other = p[1 - m.which] - p[m.which]
    if m.kind is MistakeKind.WRONG_HOLE:
        return toward_other
    sign = 1.0 if rng.integers(2) else -1.0
    return sign * m.shift_mm * toward_other / np.linalg.norm(toward_other)


def plant_mistakes(
    session: Session,
    path: Path,
    truth: KinematicModel,
    mistakes: Sequence[Mistake],
    rng: np.random.Generator,
) -> Session:
    """``session`` rewritten at ``path`` with ``mistakes`` made by the arm ``truth``.

    Each spoilt record keeps its own reading noise: the readings move by what
    moves the true tip, from the record's own readings.
    """
    by_record = {(m.is_articulation, m.where, m.which): m for m in mistakes}

    def edit(articulation: bool) -> Edit:
        def move(where: int, which: int, q: NDArray[np.float64]) -> NDArray[np.float64]:
            m = by_record.get((articulation, where, which))
            if m is None:
                return q
            return displaced_readings(truth, q, _shift(session, truth, m, rng))[0]

        return move

    return rewrite_session(session, path, insertion=edit(False), spat=edit(True))


def without_mistakes(session: Session, path: Path, mistakes: Sequence[Mistake]) -> Session:
    """``session`` rewritten at ``path`` without the records ``mistakes`` name (pairs whole)."""
    pairs = {(m.where, h) for m in mistakes if not m.is_articulation for h in (0, 1)}
    arts = {(m.where, m.which) for m in mistakes if m.is_articulation}
    return rewrite_session(session, path, drop=pairs, drop_spat=arts)
