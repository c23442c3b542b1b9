"""Rewriting session files record by record, for tests that plant or remove records."""

from __future__ import annotations

from collections.abc import Callable, Collection
from pathlib import Path

import numpy as np

from idcmm.calibration.session import Session
from idcmm.calibration.simulation.mistakes import rewrite_session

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
    """Rewrite ``src`` at ``path``, optionally editing insertion readings, dropping
    insertions or leaving out the repeats or the articulations."""
    return rewrite_session(
        src, path, insertion=edit, drop=drop, repeats=repeats, articulations=spat
    )
