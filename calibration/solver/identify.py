"""What the fixture can and cannot tell: identifiability and parameter uncertainty.

Distances between the two holes and the parallelism of the two stylus axes do
not change under a rigid motion of the base frame, so any combination of the
29 unknowns that only moves the base frame is invisible. In the DH chain a
rotation about the first joint axis is absorbed by ``e1`` and a translation
along it by ``d1``; other base motions are not expressible by the parameters,
so those two are the rigid-motion null directions. When D is free, a common
scaling of every length (a, d, h and D) leaves every distance residual zero
at a perfect fit, so the scale is unobservable too.

This module finds such directions from the singular values of the residual
Jacobian (each column scaled by its parameter's typical size,
:data:`PARAMETER_SCALES`, so that mm, degrees and the scales ``f`` compare),
names each unidentifiable parameter or combination, picks which parameters
to hold at nominal, and turns the Jacobian and the residual variance into
standard uncertainties.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from idcmm.calibration.model import (
    INDEX_D,
    N_JOINTS,
    N_PARAMETERS,
    PARAMETER_NAMES,
    SLICE_E,
    SLICE_F,
)
from idcmm.calibration.solver.cost import kinematics

#: Typical size of each unknown's error (and the weak prior's standard
#: deviation in :mod:`.solve`): 1 mm for lengths, 1° for angles and offsets,
#: 0.01 for the reading scales f, 0.1 mm for D. Table 2 moves from Table 1
#: by at most about these amounts (α2 by 1°, d1 by 0.4 mm, f2 by 0.009).
PARAMETER_SCALES: NDArray[np.float64] = np.array(
    [
        *(1.0,) * 5,  # a (mm)
        *(1.0,) * 5,  # alpha (deg)
        *(1.0,) * 5,  # d (mm)
        *(1.0,) * 5,  # e (deg)
        *(0.01,) * 5,  # f
        1.0,
        1.0,
        1.0,  # h (mm)
        0.1,  # D (mm)
    ]
)

#: Relative singular value below which a direction is unidentifiable (exact
#: invariances sit at ~1e-13; the weakest physical directions far above).
NULL_TOL = 1e-12
#: Relative singular value below which a direction is numerically unidentifiable
#: at the solution: its parameters are determined no better than ~1e-8 of the
#: residual scale, which rounding and any model imperfection exceed. The nearly
#: parallel joints 2 and 3 of the paper's arm fall here (d2 − d3: ~3e-11).
NUMERIC_TOL = 1e-8
#: Relative singular value below which an identifiable direction is "weak".
WEAK_TOL = 1e-3

#: When a null direction can be removed by several parameters, fix these first:
#: the base-frame ones (rigid motion), then the stylus length, then the last
#: link's lengths (redundant with the tip offset), then D.
PREFER_TO_FIX: tuple[str, ...] = ("e1", "d1", "hz", "a5", "d5", "D")

#: Why each parameter the analysis usually fixes cannot be learned (for reports).
REASONS: dict[str, str] = {
    "e1": "rigid motion: a rotation of the base frame about joint 1's axis",
    "d1": "rigid motion: a translation of the base frame along joint 1's axis",
    "hz": "the tip sliding along the stylus axis (both holes are parallel)",
    "a5": "redundant with the tip offset hx (both translate the tip after joint 5)",
    "d5": "redundant with the tip offset hy (both translate the tip after joint 5)",
    "D": "a common scale of every length (only with D free)",
}

LENGTH_NAMES = tuple(n for n in PARAMETER_NAMES if n[0] in "adh" and not n.startswith("alpha"))


@dataclass(frozen=True)
class Direction:
    """One direction in parameter space: its name and relative singular value."""

    name: str
    coefficients: dict[str, float]
    relative_singular_value: float
    #: The parameter whose holding removes this direction (unidentifiable ones only).
    held: str = ""


@dataclass(frozen=True)
class Identifiability:
    """What the SVD of the scaled residual Jacobian says about the free unknowns."""

    free: tuple[str, ...]
    singular_values: NDArray[np.float64]  # relative to the largest, descending
    unidentifiable: tuple[Direction, ...]
    to_fix: tuple[str, ...]
    weak: tuple[Direction, ...]
    condition_number: float  # of the identifiable part (largest / smallest kept)

    def summary(self) -> dict[str, object]:
        return {
            "free": list(self.free),
            "unidentifiable": [d.name for d in self.unidentifiable],
            "fixed_for_identifiability": list(self.to_fix),
            "weak": [
                {"direction": d.name, "relative_singular_value": d.relative_singular_value}
                for d in self.weak
            ],
            "condition_number": self.condition_number,
            "relative_singular_values": self.singular_values.tolist(),
        }


def name_direction(
    vector: NDArray[np.float64], names: Sequence[str], *, floor: float = 0.05, terms: int = 4
) -> str:
    """``'e1'`` or ``'d2 − 0.98·d3'``: the (at most ``terms``) largest parts of a direction."""
    v = np.asarray(vector, dtype=np.float64)
    lead = int(np.argmax(np.abs(v)))
    v = v / v[lead]
    parts = [names[lead]]
    for i in np.argsort(-np.abs(v)):
        if i == lead or abs(v[i]) < floor:
            continue
        if len(parts) == terms:
            parts.append("…")
            break
        sign = "−" if v[i] < 0 else "+"
        parts.append(f"{sign} {abs(v[i]):.2g}·{names[i]}")
    return " ".join(parts)


def analyse(
    jacobian: NDArray[np.float64],
    free: Sequence[int],
    *,
    null_tol: float = NULL_TOL,
    weak_tol: float = WEAK_TOL,
) -> Identifiability:
    """Identifiability of the unknowns ``free`` (indices into the 29) from a Jacobian.

    ``jacobian`` is (m, 29) per unit of each parameter, rows already divided
    by each residual's noise. Columns are scaled by :data:`PARAMETER_SCALES`
    before the SVD. The parameters to fix are chosen by a pivoted QR of the
    null-space basis: the rows of the basis that best span it, so holding
    those parameters removes every null direction.
    """
    idx = np.asarray(free, dtype=np.int64)
    names = [PARAMETER_NAMES[i] for i in idx]
    j = jacobian[:, idx] * PARAMETER_SCALES[idx]
    _, s, vt = np.linalg.svd(j, full_matrices=False)
    rel = s / s[0] if s[0] > 0 else np.zeros_like(s)
    null = rel < null_tol
    basis = vt[null].T  # (n, k)
    k = basis.shape[1]
    to_fix: list[str] = []
    directions: list[Direction] = []
    if k:
        _, _, piv = scipy.linalg.qr(basis.T, pivoting=True)
        # a preferred parameter only where it is a real part of the null space: hz
        # is a 0.002 part of d5 + hy when alpha5 is 0.09° off a right angle, and
        # holding it would hold a parameter the articulations see
        weight = np.linalg.norm(basis, axis=1)
        order = [
            names.index(p)
            for p in PREFER_TO_FIX
            if p in names and weight[names.index(p)] >= 0.1 * weight.max()
        ]
        order += [int(i) for i in piv if int(i) not in order]
        chosen: list[int] = []
        for i in order:  # greedy: a parameter is fixed if it removes one more direction
            if np.linalg.matrix_rank(basis[[*chosen, i], :], tol=1e-6) > len(chosen):
                chosen.append(i)
            if len(chosen) == k:
                break
        rows = np.array(sorted(chosen))
        to_fix = [names[r] for r in rows]
        # a basis with a 1 on each fixed parameter: each direction reads by name
        sparse = basis @ np.linalg.inv(basis[rows, :])
        sparse[np.abs(sparse) < 1e-9] = 0.0
        for c, _row in enumerate(rows):
            col = sparse[:, c]
            coeffs = {names[i]: float(col[i]) for i in np.flatnonzero(col)}
            sv = float(np.linalg.norm(j @ col) / (s[0] * np.linalg.norm(col)))
            directions.append(Direction(name_direction(col, names), coeffs, sv, names[_row]))
    weak = [
        Direction(
            name_direction(vt[i], names),
            {names[t]: float(vt[i, t]) for t in np.flatnonzero(np.abs(vt[i]) >= 0.05)},
            float(rel[i]),
        )
        for i in range(len(s))
        if not null[i] and rel[i] < weak_tol
    ]
    kept = rel[~null]
    cond = float(kept[0] / kept[-1]) if kept.size else float("inf")
    return Identifiability(tuple(names), rel, tuple(directions), tuple(to_fix), tuple(weak), cond)


def scale_direction(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """The common-scaling direction: every length (a, d, h) and D grow in proportion."""
    v = np.zeros(N_PARAMETERS)
    for i, name in enumerate(PARAMETER_NAMES):
        if name in LENGTH_NAMES or i == INDEX_D:
            v[i] = x[i]
    return v


def scale_observability(
    jacobian: NDArray[np.float64], x: NDArray[np.float64], free: Sequence[int]
) -> float:
    """Relative singular value of the common-scale direction (0: unobservable at a perfect fit)."""
    idx = np.asarray(free, dtype=np.int64)
    v = scale_direction(x)[idx] / PARAMETER_SCALES[idx]
    j = jacobian[:, idx] * PARAMETER_SCALES[idx]
    top = np.linalg.norm(j, 2)
    return float(np.linalg.norm(j @ v) / (np.linalg.norm(v) * top)) if top > 0 else 0.0


def covariance(jacobian: NDArray[np.float64], residual_variance: float) -> NDArray[np.float64]:
    """Parameter covariance ``s² (JᵀJ)⁻¹`` for a Jacobian of noise-normalised residuals.

    ``jacobian`` includes any prior rows, so weak directions get the prior's
    uncertainty instead of infinity. Computed through the SVD for stability.
    """
    _, s, vt = np.linalg.svd(jacobian, full_matrices=False)
    keep = s > s[0] * 1e-12
    inv = (vt[keep].T / s[keep] ** 2) @ vt[keep]
    return residual_variance * inv


def perfect_fit_partner(
    x: NDArray[np.float64],
    q0: NDArray[np.float64],
    q1: NDArray[np.float64],
    beta_deg: Sequence[float] = (0.0,) * N_JOINTS,
    *,
    steps: int = 4,
) -> NDArray[np.float64]:
    """Hole-1 readings near ``q1`` that the model ``x`` fits perfectly, given hole 0.

    Invariances that hold only at a perfect fit (a base rotation about joint
    1, the tip sliding along the stylus, the common scale) are hidden by the
    misfit of a real session: a few Gauss–Newton steps per location (batched)
    move each hole-1 reading until, under ``x``, its tip lies D from hole 0's
    across the axis and its axis is hole 0's. The design (where the fixture
    was placed) stays the session's; only the misfit goes.
    """
    p0, z0, _, _ = kinematics(x, q0, beta_deg, derivatives=False)
    q = q1.copy()
    for _ in range(steps):
        p1, z1, dp, dz = kinematics(x, q, beta_deg)
        assert dp is not None and dz is not None
        u = p1 - p0
        u -= np.einsum("mk,mk->m", u, z0)[:, None] * z0
        target = p0 + x[INDEX_D] * u / np.linalg.norm(u, axis=1, keepdims=True)
        res = np.concatenate((p1 - target, 100.0 * (z1 - z0)), axis=1)  # (m, 6)
        # d/dθ_i = f_i · d/de_i (Eq. 11)
        f = x[SLICE_F]
        jac = np.concatenate((dp[:, :, SLICE_E] * f, 100.0 * dz[:, :, SLICE_E] * f), axis=1)
        jt = np.transpose(jac, (0, 2, 1))
        step = np.linalg.solve(jt @ jac + 1e-12 * np.eye(N_JOINTS), -(jt @ res[:, :, None]))
        q = q + step[:, :, 0]
    return q
