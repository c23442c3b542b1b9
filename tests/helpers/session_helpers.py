"""Rewriting session files record by record, for tests that plant or remove records."""

from __future__ import annotations

from collections.abc import Callable, Collection
from pathlib import Path

import numpy as np

from idcmm.calibration.session import Session, SessionWriter, read_session

Edit = Callable[[int, int, np.ndarray], np.ndarray]


def copy_session(
    src: Session,
    path: Path,
    edit: Edit | None = None,
    drop: Collection[tuple[int, int]] = (),
    *,
    repeats: bool = True,
    spat: bool = True,
) -> Session:
    """Rewrite ``src`` at ``path`` (its header's fixture, arm and counts per revolution),
    optionally editing insertion readings, dropping insertions or leaving out the repeats."""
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
            if edit is not None:
                q = edit(loc, hole, q)
            w.insertion(
                location=loc,
                hole=hole,
                joint_deg=q,
                joint_std_deg=rec.joint_std_deg,
                samples=rec.samples,
                validation=rec.validation,
            )
        for rec in src.repeats if repeats else ():
            w.insertion(
                location=rec.location,
                hole=rec.hole,
                joint_deg=rec.joint_deg,
                joint_std_deg=rec.joint_std_deg,
                samples=rec.samples,
                kind="repeat",
            )
        for (place, art), r in sorted(src.spat.items()) if spat else ():
            w.spat(
                place=place,
                articulation=art,
                joint_deg=r.joint_deg,
                joint_std_deg=r.joint_std_deg,
                samples=r.samples,
            )
    return read_session(path)
