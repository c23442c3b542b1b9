"""Inverse kinematics of the arm model: poses to joint angles to sensor readings.

The simulator needs the opposite of :mod:`.model`: given where the stylus tip
is and which way the stylus points, find the true joint angles γ (IK), and
given γ, find the sensor readings θ a real arm would report (the inverse of
Eq. 11, γ = f·θ + e, with θ in [0, 360) as an encoder count gives it).

The IK is a batched Levenberg–Marquardt iteration (per-row adaptive
damping) on five residuals: the tip error (3) and the stylus
axis's deviation from the wanted axis in a tangent basis of the wanted axis
(2). Its Jacobian is central finite differences of the vectorised model, so
one iteration for N targets is a dozen model calls on (N, 5) arrays and never
a Python loop over targets. Rows that fail from the planar seed get a second
try from a coarse search over the wrist joints.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from idcmm.calibration.model import N_JOINTS, KinematicModel


class IKMiss(enum.StrEnum):
    """Why a row of :func:`solve_branch` is not ``ok`` (a str, so it prints as its reason)."""

    NONE = ""  # the row is ok
    NO_CONVERGENCE = "no convergence"
    ELBOW_DOWN = "elbow down"
    OTHER_WRIST_BRANCH = "other wrist branch"


#: A converged IK answer puts the tip within this of the target (mm) and the
#: axis within this of the wanted axis (as a vector difference, so radians).
IK_TOLERANCE = 1e-9

#: Residual weight of the axis terms: 1 rad of axis error counts as this many mm.
_AXIS_WEIGHT_MM = 100.0
_FD_STEP_DEG = 1e-6


def joint_corrections(model: KinematicModel) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The Eq. 11 offsets e (deg) and scales f of the model's joints, each (5,)."""
    e = np.array([j.offset_deg for j in model.joints], dtype=np.float64)
    f = np.array([j.scale for j in model.joints], dtype=np.float64)
    return e, f


def readings_from_gamma(model: KinematicModel, gamma_deg: ArrayLike) -> NDArray[np.float64]:
    """Sensor readings θ in [0, 360) with f·θ + e ≡ γ (mod 360), shape (N, 5).

    A joint whose scale f is below 1 covers only 360·f degrees of γ with
    readings in [0, 360): a γ in the remaining gap (just below e, modulo 360)
    has no reading, and asking for one raises ``ValueError`` naming the rows
    and joints, because a real arm there would report a reading the model maps
    to a different angle. Where f > 1 two readings may fit; the smaller is
    returned.
    """
    g = np.asarray(gamma_deg, dtype=np.float64)
    if g.ndim == 1:
        g = g[np.newaxis, :]
    if g.ndim != 2 or g.shape[1] != N_JOINTS:
        raise ValueError(f"`gamma_deg` must have shape (N, {N_JOINTS}) or ({N_JOINTS},)")
    e, f = joint_corrections(model)
    y = np.mod(g - e, 360.0)
    theta = y / f
    gap = theta >= 360.0
    if gap.any():
        rows, cols = np.nonzero(gap)
        shown = ", ".join(f"row {r} joint {c + 1}" for r, c in zip(rows[:8], cols[:8], strict=True))
        raise ValueError(
            f"no sensor reading in [0, 360) gives these joint angles ({shown}"
            f"{', ...' if rows.size > 8 else ''}): a joint with scale f < 1 cannot "
            "reach the last 360·(1 − f) degrees below its offset e"
        )
    return theta


def reading_from_gamma_one(
    offsets: Sequence[float], scales: Sequence[float], gamma_deg: Sequence[float]
) -> tuple[float, ...]:
    """Plain-Python :func:`readings_from_gamma` for one pose, clamping instead of raising.

    Joint sources call this for every sample; a γ in the gap of a joint with
    f < 1 gets the nearer end of [0, 360), as an encoder wrapping there would.
    """
    out = []
    for g, e, f in zip(gamma_deg, offsets, scales, strict=True):
        theta = ((g - e) % 360.0) / f
        if theta >= 360.0:
            theta = 0.0 if theta - 360.0 < (360.0 / f - theta) else math.nextafter(360.0, 0.0)
        out.append(theta)
    return tuple(out)


def gamma_from_readings(model: KinematicModel, theta_deg: ArrayLike) -> NDArray[np.float64]:
    """Eq. 11 itself, γ = f·θ + e, for readings (N, 5) or (5,)."""
    e, f = joint_corrections(model)
    t = np.asarray(theta_deg, dtype=np.float64)
    return np.atleast_2d(t * f + e)


def tangent_basis(axes: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Two unit vectors (N, 3) each, perpendicular to each unit axis and to each other."""
    helper = np.where(
        (np.abs(axes[:, 0]) < 0.9)[:, np.newaxis], np.array([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0]
    )
    u = np.cross(axes, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(axes, u)
    return u, v


def _pose_of_gamma(
    model: KinematicModel, gamma_deg: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Tip and axis for true joint angles γ (bypassing Eq. 11 by undoing it exactly)."""
    e, f = joint_corrections(model)
    return model.tip_and_axis((gamma_deg - e) / f)


def _residuals(
    model: KinematicModel,
    gamma_deg: NDArray[np.float64],
    points: NDArray[np.float64],
    u: NDArray[np.float64],
    v: NDArray[np.float64],
) -> NDArray[np.float64]:
    tip, z = _pose_of_gamma(model, gamma_deg)
    return np.concatenate(
        (
            tip - points,
            _AXIS_WEIGHT_MM * np.einsum("ij,ij->i", z, u)[:, np.newaxis],
            _AXIS_WEIGHT_MM * np.einsum("ij,ij->i", z, v)[:, np.newaxis],
        ),
        axis=1,
    )


def solve_pose(
    model: KinematicModel,
    points_mm: ArrayLike,
    axes: ArrayLike,
    seed_gamma_deg: ArrayLike,
    *,
    max_iter: int = 100,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Batched Levenberg–Marquardt: true joint angles γ (N, 5) putting tip and axis on target.

    Every row keeps its own damping: a step that lowers the row's residual is
    taken and the damping shrinks towards a plain Newton step; one that does
    not is refused and the damping grows, so rows near the wrist singularity
    walk where Newton alone would jump to another branch or diverge. Returns
    ``(gamma_deg, error)`` where ``error`` (N,) is the final tip error in mm
    plus the axis error (the norm of the vector difference, dimensionless), so
    a caller can decide per row what converged. The axis's sign matters: a
    stylus pointing the other way leaves a residual near 2.
    """
    p = np.atleast_2d(np.asarray(points_mm, dtype=np.float64))
    n = p.shape[0]
    a = np.broadcast_to(np.atleast_2d(np.asarray(axes, dtype=np.float64)), (n, 3))
    g = np.broadcast_to(np.atleast_2d(np.asarray(seed_gamma_deg, dtype=np.float64)), (n, 5))
    g = g.copy()
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    u, v = tangent_basis(a)
    lam = np.full(n, 1e-6)
    cost = np.sum(_residuals(model, g, p, u, v) ** 2, axis=1)
    active = cost > (0.01 * IK_TOLERANCE) ** 2
    h = _FD_STEP_DEG
    eye = np.eye(N_JOINTS)
    for _ in range(max_iter):
        idx = np.nonzero(active)[0]
        if idx.size == 0:
            break
        gi, pi, ui, vi = g[idx], p[idx], u[idx], v[idx]
        r = _residuals(model, gi, pi, ui, vi)
        # Central differences, one joint at a time, all rows at once: (m, 5 res, 5 joints).
        jac = np.empty((idx.size, N_JOINTS, N_JOINTS))
        for k in range(N_JOINTS):
            step = h * eye[k]
            jac[:, :, k] = (
                _residuals(model, gi + step, pi, ui, vi) - _residuals(model, gi - step, pi, ui, vi)
            ) / (2 * h)
        jt = np.transpose(jac, (0, 2, 1))
        jtj = jt @ jac
        diag = np.einsum("mii->mi", jtj)
        lhs = jtj + (lam[idx, None] * diag + 1e-12)[:, :, None] * eye
        delta = np.linalg.solve(lhs, -(jt @ r[:, :, None]))[:, :, 0]
        # Never more than 10 degrees a step: a far seed walks instead of jumping branches.
        big = np.max(np.abs(delta), axis=1, keepdims=True)
        delta *= np.minimum(1.0, 10.0 / np.maximum(big, 1e-300))
        trial = gi + delta
        new_cost = np.sum(_residuals(model, trial, pi, ui, vi) ** 2, axis=1)
        better = new_cost < cost[idx]
        g[idx[better]] = trial[better]
        cost[idx[better]] = new_cost[better]
        lam[idx] = np.where(better, np.maximum(lam[idx] / 10.0, 1e-12), lam[idx] * 10.0)
        small = np.max(np.abs(delta), axis=1) < 1e-12
        done = (cost[idx] <= (0.01 * IK_TOLERANCE) ** 2) | (small & better) | (lam[idx] > 1e12)
        active[idx[done]] = False
    tip, z = _pose_of_gamma(model, g)
    err = np.linalg.norm(tip - p, axis=1) + np.linalg.norm(z - a, axis=1)
    return g, err


def wrap180(x: ArrayLike) -> NDArray[np.float64]:
    """Angles (deg) wrapped into [-180, 180)."""
    return (np.asarray(x, dtype=np.float64) + 180.0) % 360.0 - 180.0


def seed_pose(
    model: KinematicModel,
    points_mm: ArrayLike,
    axes: ArrayLike,
    *,
    wrist_flipped: ArrayLike | bool = False,
) -> NDArray[np.float64]:
    """A starting γ (N, 5) for :func:`solve_pose` on the elbow-up branch.

    Treats the arm as planar (joint 1 turns a plane holding the upper arm
    ``a2`` and the forearm ``d4``; the small offsets are left to Newton): the
    wrist centre lies a stylus length behind the tip, the shoulder–elbow–wrist
    triangle gives γ2 and γ3 with the elbow above the shoulder–wrist line, and
    γ5 bends the stylus from the forearm onto the wanted axis. The wrist is
    flipped by turning joint 4 half a turn and bending joint 5 the other way.
    """
    p = np.atleast_2d(np.asarray(points_mm, dtype=np.float64))
    a = np.broadcast_to(np.atleast_2d(np.asarray(axes, dtype=np.float64)), p.shape)
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    flip = np.broadcast_to(np.asarray(wrist_flipped, dtype=bool), (p.shape[0],))
    j = model.joints
    stylus = float(np.hypot(model.tip_mm[2] + j[4].d_mm, j[4].a_mm))
    wrist = p - stylus * a
    g1 = np.arctan2(wrist[:, 1], wrist[:, 0])
    r = np.hypot(wrist[:, 0], wrist[:, 1]) - j[0].a_mm
    z = wrist[:, 2] - j[0].d_mm
    l1 = j[1].a_mm
    l2 = float(np.hypot(j[3].d_mm, j[2].a_mm))
    dist = np.hypot(r, z)
    cos_b = np.clip((l1**2 + dist**2 - l2**2) / (2 * l1 * np.maximum(dist, 1e-9)), -1.0, 1.0)
    g2 = np.arctan2(z, r) + np.arccos(cos_b)
    psi = np.arctan2(z - l1 * np.sin(g2), r - l1 * np.cos(g2))  # forearm direction in the plane
    g3 = psi - g2 + np.pi / 2
    radial = a[:, 0] * np.cos(g1) + a[:, 1] * np.sin(g1)
    sigma = np.arctan2(a[:, 2], radial)  # wanted stylus direction in the plane
    g5 = wrap180(np.rad2deg(sigma - psi) - 180.0)
    g4 = np.where(flip, 180.0, 0.0)
    g5 = np.where(flip, -g5, g5)
    return np.stack((np.rad2deg(g1), np.rad2deg(g2), np.rad2deg(g3), g4, g5), axis=1)


def wrap_clearance(model: KinematicModel, gamma_deg: ArrayLike) -> NDArray[np.float64]:
    """How far (deg) each pose's readings θ stay from the wrap at 0/360, (N,); < 0 in a gap.

    Noise that carries a reading across the wrap changes its γ by 360·(f − 1),
    a gross error no real arm makes inside its range, so the simulator plans
    poses whose readings keep clear of it.
    """
    g = np.atleast_2d(np.asarray(gamma_deg, dtype=np.float64))
    e, f = joint_corrections(model)
    theta = np.mod(g - e, 360.0) / f
    return np.min(np.minimum(theta, 360.0 - theta), axis=1)


def branch_of(gamma_deg: ArrayLike) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """(elbow up, wrist flipped) of true joint angles γ (N, 5).

    Elbow up: the forearm turns down from the upper arm, |γ3| < 90° (wrapped).
    Wrist flipped: joint 4 turned over, |γ4| > 90° (wrapped); unflipped it is near 0.
    """
    g = np.atleast_2d(np.asarray(gamma_deg, dtype=np.float64))
    return np.abs(wrap180(g[:, 2])) < 90.0, np.abs(wrap180(g[:, 3])) > 90.0


def solve_branch(
    model: KinematicModel,
    points: NDArray[np.float64],
    axes: NDArray[np.float64],
    flipped: NDArray[np.bool_],
    seed_gamma_deg: ArrayLike | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.bool_], list[IKMiss]]:
    """IK from the geometric seed (or ``seed_gamma_deg``) plus its checks, for N targets.

    Returns ``(gamma, ok, reasons)``: γ (N, 5) wrapped to [-180, 180), whether
    each row converged (:data:`IK_TOLERANCE`) with the elbow up and the wanted
    wrist posture, and why each row that did not missed (:class:`IKMiss`).
    """
    seed = (
        seed_pose(model, points, axes, wrist_flipped=flipped)
        if seed_gamma_deg is None
        else np.broadcast_to(
            np.atleast_2d(np.asarray(seed_gamma_deg, float)), (points.shape[0], N_JOINTS)
        )
    )
    gamma, err = solve_pose(model, points, axes, seed)
    gamma = wrap180(gamma)
    elbow_up, wrist = branch_of(gamma)
    converged = err < IK_TOLERANCE
    ok = converged & elbow_up & (wrist == flipped)
    if seed_gamma_deg is None and not ok.all():
        # A stylus tilted out of the arm's plane needs joint 4 turned, which the
        # planar seed leaves at 0 or 180: search the wrist for those rows, again.
        redo = np.nonzero(~ok)[0]
        seed2 = wrist_seed(model, seed[redo], axes[redo], flipped[redo])
        g2, e2 = solve_pose(model, points[redo], axes[redo], seed2)
        g2 = wrap180(g2)
        up2, wr2 = branch_of(g2)
        ok2 = (e2 < IK_TOLERANCE) & up2 & (wr2 == flipped[redo])
        gamma[redo[ok2]] = g2[ok2]
        elbow_up[redo[ok2]] = True
        converged[redo[ok2]] = True
        ok[redo[ok2]] = True
    reasons = [_miss(o, c, e) for o, c, e in zip(ok, converged, elbow_up, strict=True)]
    return gamma, ok, reasons


def _miss(ok: bool, converged: bool, elbow_up: bool) -> IKMiss:
    if ok:
        return IKMiss.NONE
    if not converged:
        return IKMiss.NO_CONVERGENCE
    return IKMiss.OTHER_WRIST_BRANCH if elbow_up else IKMiss.ELBOW_DOWN


def wrist_seed(
    model: KinematicModel,
    seed_gamma_deg: NDArray[np.float64],
    axes: NDArray[np.float64],
    flipped: NDArray[np.bool_],
    step_deg: float = 15.0,
) -> NDArray[np.float64]:
    """``seed_gamma_deg`` with γ4, γ5 replaced by the grid point whose stylus axis fits best.

    γ1…γ3 stay as given; the grid spans joint 4 over the requested wrist
    posture (|γ4| < 90° or > 90°) and joint 5 over a full turn.
    """
    m = seed_gamma_deg.shape[0]
    g4, g5 = np.meshgrid(
        np.arange(-90.0 + step_deg / 2, 90.0, step_deg), np.arange(-180.0, 180.0, step_deg)
    )
    grid = np.stack((g4.ravel(), g5.ravel()), axis=1)  # (K, 2), the unflipped half
    k = grid.shape[0]
    cand = np.repeat(seed_gamma_deg, k, axis=0)
    cand[:, 3:] = np.tile(grid, (m, 1))
    cand[:, 3] += np.repeat(np.where(flipped, 180.0, 0.0), k)
    _, z = _pose_of_gamma(model, cand)
    miss = np.linalg.norm(z - np.repeat(axes, k, axis=0), axis=1).reshape(m, k)
    best = np.argmin(miss, axis=1)
    return cand.reshape(m, k, N_JOINTS)[np.arange(m), best]


def within_reach(
    model: KinematicModel, points_mm: ArrayLike, axes: ArrayLike, margin_mm: float = 25.0
) -> NDArray[np.bool_]:
    """A cheap test (N,): is each target's wrist centre within the arm's stretch?

    In the planar picture of :func:`seed_pose` the shoulder–wrist distance
    cannot exceed upper arm plus forearm; ``margin_mm`` covers the small
    offsets that picture leaves out, so only targets clearly beyond are
    skipped before any Newton iteration is spent on them.
    """
    p = np.atleast_2d(np.asarray(points_mm, dtype=np.float64))
    a = np.broadcast_to(np.atleast_2d(np.asarray(axes, dtype=np.float64)), p.shape)
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    j = model.joints
    wrist = p - float(np.hypot(model.tip_mm[2] + j[4].d_mm, j[4].a_mm)) * a
    r = np.hypot(wrist[:, 0], wrist[:, 1]) - j[0].a_mm
    z = wrist[:, 2] - j[0].d_mm
    reach = abs(j[1].a_mm) + float(np.hypot(j[3].d_mm, j[2].a_mm)) + abs(j[3].a_mm)
    return np.hypot(r, z) < reach + margin_mm
