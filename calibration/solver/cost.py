"""The fixture cost of Eqs. 12–13 as a residual vector, with its analytic Jacobian.

Each fixture location ``j`` contributes five residuals, the square roots of
the five terms of Eq. 12:

    r_j = ( √w1 (D − |p⁰ − p¹|),  √w2 (1 − z⁰·z¹),  √w3 (z⁰×z¹)_x,  √w4 (z⁰×z¹)_y,  √w5 (z⁰×z¹)_z )

so that Eq. 13 is ``F = Σ_j |r_j|²``. Least squares wants the vector, SPSA
the sum; both come from one evaluation here.

Default weights (:data:`DEFAULT_WEIGHTS`): the distance term is in mm, the
direction terms are dimensionless (≈ radians of misalignment), so equal
weights would make a 0.1 mm distance error count as much as a 6° tilt. We
weight the direction terms by ``L² = (100 mm)²``: a misalignment δ then costs
as much as the displacement ``δ·L`` it causes over a stylus-sized lever arm
(the paper's stylus is 134 mm). Least squares in :mod:`.solve` replaces these
by the measured noise of each term.

Forward kinematics is re-implemented here with derivatives: one pass over the
five joints (batched over every reading, never over locations) keeps each
joint's axis ``z_{i−1}``, its origin, and its common-normal axis ``x_i``; the
derivative of the tip and stylus axis with respect to every DH constant is
then a cross product with those (a joint-angle or α change is a rotation about
a known line, a length change a translation along a known axis). It agrees
with :func:`idcmm.calibration.model.forward` to rounding.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from idcmm.calibration.model import (
    INDEX_D,
    N_JOINTS,
    N_PARAMETERS,
    SLICE_A,
    SLICE_ALPHA,
    SLICE_D,
    SLICE_E,
    SLICE_F,
    SLICE_TIP,
)

#: Residuals per location, in this order.
TERM_NAMES: tuple[str, ...] = ("distance", "dot", "cross_x", "cross_y", "cross_z")
N_TERMS = len(TERM_NAMES)

#: w1…w5 of Eq. 12 (mm⁻² for the distance, mm² × rad⁻² for the direction terms,
#: i.e. a 100 mm lever arm; see the module docstring).
DEFAULT_WEIGHTS: tuple[float, ...] = (1.0, 1.0e4, 1.0e4, 1.0e4, 1.0e4)

_DEG = np.pi / 180.0


def _check_weights(weights: ArrayLike) -> NDArray[np.float64]:
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (N_TERMS,):
        raise ValueError(f"`weights` must have {N_TERMS} values (w1…w5), got shape {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError(f"`weights` must be finite and non-negative, got {w.tolist()}")
    return w


def check_readings(name: str, q: ArrayLike) -> NDArray[np.float64]:
    """Joint readings as an (M, 5) float array; ``ValueError`` naming ``name`` otherwise."""
    a = np.asarray(q, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != N_JOINTS:
        raise ValueError(f"`{name}` must have shape (M, {N_JOINTS}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"`{name}` holds non-finite joint readings")
    return a


def _constant_rotation(alpha_deg: float, beta_deg: float) -> NDArray[np.float64]:
    ca, sa = np.cos(alpha_deg * _DEG), np.sin(alpha_deg * _DEG)
    cb, sb = np.cos(beta_deg * _DEG), np.sin(beta_deg * _DEG)
    # RotX(alpha) · RotY(beta)
    return np.array([[cb, 0.0, sb], [sa * sb, ca, -sa * cb], [-ca * sb, sa, ca * cb]])


def _cross(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Cross product along axis 1 (broadcasting): ``np.cross`` is several times slower here."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=1)


def kinematics(
    x: ArrayLike,
    q: NDArray[np.float64],
    beta_deg: Sequence[float] = (0.0,) * N_JOINTS,
    *,
    derivatives: bool = True,
) -> tuple[
    NDArray[np.float64],
    NDArray[np.float64],
    NDArray[np.float64] | None,
    NDArray[np.float64] | None,
]:
    """Tips ``p`` (N, 3), stylus axes ``z`` (N, 3) and their derivatives (N, 3, 29).

    ``x`` is the canonical 29-vector, ``q`` the sensor readings θ (N, 5) in
    degrees. Derivatives are per unit of each parameter (mm, degree, or 1);
    the column of D is zero (D is not part of the arm).
    """
    v = np.asarray(x, dtype=np.float64)
    a, alpha, d = v[SLICE_A], v[SLICE_ALPHA], v[SLICE_D]
    e, f, h = v[SLICE_E], v[SLICE_F], v[SLICE_TIP]
    n = q.shape[0]
    gamma = (q * f + e) * _DEG  # Eq. 11
    cg, sg = np.cos(gamma), np.sin(gamma)
    rot = np.broadcast_to(np.eye(3), (n, 3, 3))
    origin = np.zeros((n, 3))
    axes_z: list[NDArray[np.float64]] = []  # z_{i-1}: joint i's rotation axis
    origins_z: list[NDArray[np.float64]] = []  # a point on it
    axes_x: list[NDArray[np.float64]] = []  # x_i: the common normal, α_i's axis
    origins_x: list[NDArray[np.float64]] = []
    for i in range(N_JOINTS):
        z_prev = rot[:, :, 2]
        axes_z.append(z_prev)
        origins_z.append(origin)
        c, s = cg[:, i, None], sg[:, i, None]
        # columns x and y of rot · RotZ(gamma); the z column does not change
        x_col = rot[:, :, 0] * c + rot[:, :, 1] * s
        y_col = rot[:, :, 1] * c - rot[:, :, 0] * s
        origin = origin + z_prev * d[i] + x_col * a[i]
        axes_x.append(x_col)
        origins_x.append(origin)
        rz = np.stack((x_col, y_col, z_prev), axis=2)
        rot = rz @ _constant_rotation(alpha[i], beta_deg[i])
    p = origin + rot @ h
    z = rot[:, :, 2]
    if not derivatives:
        return p, z, None, None
    dp = np.zeros((n, 3, N_PARAMETERS))
    dz = np.zeros((n, 3, N_PARAMETERS))
    zi = np.stack(axes_z, axis=2)  # (n, 3, 5)
    oi = np.stack(origins_z, axis=2)
    xi = np.stack(axes_x, axis=2)
    xo = np.stack(origins_x, axis=2)
    # rotation about joint i's axis by one degree of gamma_i
    dp_gamma = _cross(zi, p[:, :, None] - oi) * _DEG
    dz_gamma = _cross(zi, z[:, :, None]) * _DEG
    dp[:, :, SLICE_E] = dp_gamma
    dz[:, :, SLICE_E] = dz_gamma
    dp[:, :, SLICE_F] = dp_gamma * q[:, None, :]
    dz[:, :, SLICE_F] = dz_gamma * q[:, None, :]
    dp[:, :, SLICE_D] = zi
    dp[:, :, SLICE_A] = xi
    dp[:, :, SLICE_ALPHA] = _cross(xi, p[:, :, None] - xo) * _DEG
    dz[:, :, SLICE_ALPHA] = _cross(xi, z[:, :, None]) * _DEG
    dp[:, :, SLICE_TIP] = rot
    return p, z, dp, dz


def _constant_rotations(alpha_deg: NDArray[np.float64], beta_deg: ArrayLike) -> NDArray[np.float64]:
    """RotX(alpha) · RotY(beta) for every parameter set and joint: (P, 5, 3, 3)."""
    ca, sa = np.cos(alpha_deg * _DEG), np.sin(alpha_deg * _DEG)
    out = np.zeros((*alpha_deg.shape, 3, 3))
    beta = np.asarray(beta_deg, dtype=np.float64)
    if not np.any(beta):  # RotX(alpha) alone: the usual case, and SPSA's hot path
        out[..., 0, 0] = 1.0
        out[..., 1, 1] = ca
        out[..., 1, 2] = -sa
        out[..., 2, 1] = sa
        out[..., 2, 2] = ca
        return out
    cb, sb = np.cos(beta * _DEG), np.sin(beta * _DEG)
    out[..., 0, 0] = cb
    out[..., 0, 2] = sb
    out[..., 1, 0] = sa * sb
    out[..., 1, 1] = ca
    out[..., 1, 2] = -sa * cb
    out[..., 2, 0] = -ca * sb
    out[..., 2, 1] = sa
    out[..., 2, 2] = ca * cb
    return out


def kinematics_many(
    xs: NDArray[np.float64],
    q: NDArray[np.float64],
    beta_deg: Sequence[float] = (0.0,) * N_JOINTS,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Tips and stylus axes (P, N, 3) for P parameter vectors ``xs`` (P, 29) at once.

    The cost-only path SPSA lives on: no derivatives, the tip and the axis
    pushed backwards through the chain together (as in ``model.forward``), and
    the joint constants applied as one (3, 3) @ (3, 2N) product per parameter
    set, so the numpy call count does not grow with N or P.
    """
    p_sets, n = xs.shape[0], q.shape[0]
    a, d, h = xs[:, SLICE_A], xs[:, SLICE_D], xs[:, SLICE_TIP]
    gamma = (q[None, :, :] * xs[:, None, SLICE_F] + xs[:, None, SLICE_E]) * _DEG
    cg, sg = np.cos(gamma), np.sin(gamma)
    c = _constant_rotations(xs[:, SLICE_ALPHA], beta_deg)
    v = np.empty((p_sets, 3, 2, n))  # (set, xyz, [tip, axis], reading)
    v[:, :, 0, :] = h[:, :, None]
    v[:, :, 1, :] = np.array([0.0, 0.0, 1.0])[None, :, None]
    for i in range(N_JOINTS - 1, -1, -1):
        w = (c[:, i] @ v.reshape(p_sets, 3, 2 * n)).reshape(p_sets, 3, 2, n)
        ci, si = cg[:, None, :, i], sg[:, None, :, i]
        v = np.empty_like(w)
        v[:, 0] = ci * w[:, 0] - si * w[:, 1]
        v[:, 1] = si * w[:, 0] + ci * w[:, 1]
        v[:, 2] = w[:, 2]
        v[:, 0, 0] += a[:, i, None] * ci[:, 0]
        v[:, 1, 0] += a[:, i, None] * si[:, 0]
        v[:, 2, 0] += d[:, i, None]
    return v[:, :, 0, :].transpose(0, 2, 1), v[:, :, 1, :].transpose(0, 2, 1)


@dataclass(frozen=True)
class FixtureCost:
    """Eqs. 12–13 for one set of paired readings, as functions of the 29-vector.

    ``q0`` and ``q1`` (M, 5) are the readings in hole 0 and hole 1 at each of
    the M locations; ``beta_deg`` are the model's fixed extra joint angles
    (not unknowns). Residuals are laid out location by location, five each
    (:data:`TERM_NAMES`), already multiplied by √w.
    """

    q0: NDArray[np.float64]
    q1: NDArray[np.float64]
    weights: NDArray[np.float64]
    beta_deg: tuple[float, ...] = (0.0,) * N_JOINTS

    @classmethod
    def build(
        cls,
        q0: ArrayLike,
        q1: ArrayLike,
        *,
        weights: ArrayLike = DEFAULT_WEIGHTS,
        beta_deg: Sequence[float] | None = None,
    ) -> FixtureCost:
        a0 = check_readings("q0", q0)
        a1 = check_readings("q1", q1)
        if a0.shape != a1.shape:
            raise ValueError(f"`q0` {a0.shape} and `q1` {a1.shape} must have the same shape")
        beta = tuple(float(b) for b in beta_deg) if beta_deg is not None else (0.0,) * N_JOINTS
        if len(beta) != N_JOINTS:
            raise ValueError(f"`beta_deg` must have {N_JOINTS} values, got {len(beta)}")
        return cls(a0, a1, _check_weights(weights), beta)

    def with_weights(self, weights: ArrayLike) -> FixtureCost:
        """The same readings under other weights (e.g. 1/σ² of each term)."""
        return FixtureCost(self.q0, self.q1, _check_weights(weights), self.beta_deg)

    @functools.cached_property
    def _both(self) -> NDArray[np.float64]:
        """Hole-0 readings, then hole-1 readings (2M, 5), stacked once."""
        return np.vstack((self.q0, self.q1))

    @property
    def n_locations(self) -> int:
        return int(self.q0.shape[0])

    def _check_x(self, x: ArrayLike) -> NDArray[np.float64]:
        v = np.asarray(x, dtype=np.float64)
        if v.shape != (N_PARAMETERS,):
            raise ValueError(f"`x` must have shape ({N_PARAMETERS},), got {v.shape}")
        return v

    def terms(self, x: ArrayLike) -> NDArray[np.float64]:
        """Unweighted residual terms (M, 5): D − |p⁰−p¹| (mm), 1 − z⁰·z¹, z⁰×z¹."""
        v = self._check_x(x)
        m = self.n_locations
        p, z, _, _ = kinematics(v, np.vstack((self.q0, self.q1)), self.beta_deg, derivatives=False)
        return _terms(v[INDEX_D], p[:m], p[m:], z[:m], z[m:])

    def residuals(self, x: ArrayLike) -> NDArray[np.float64]:
        """√w-weighted residual vector (5 M,)."""
        return (self.terms(x) * np.sqrt(self.weights)).ravel()

    def __call__(self, x: ArrayLike) -> float:
        """Eq. 13: the weighted sum of squares."""
        r = self.residuals(x)
        return float(r @ r)

    def cost_many(self, xs: ArrayLike) -> NDArray[np.float64]:
        """Eq. 13 for P parameter vectors ``xs`` (P, 29) in one batched evaluation."""
        v = np.asarray(xs, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != N_PARAMETERS:
            raise ValueError(f"`xs` must have shape (P, {N_PARAMETERS}), got {v.shape}")
        t = self.terms_many(v)
        return np.einsum("pmk,pmk,k->p", t, t, self.weights)

    def terms_many(self, xs: NDArray[np.float64]) -> NDArray[np.float64]:
        """Unweighted terms (P, M, 5) for P parameter vectors (P, 29): the batched path."""
        p, z = kinematics_many(xs, self._both, self.beta_deg)
        return terms_many(xs[:, INDEX_D], p, z)

    def residuals_and_jacobian(
        self, x: ArrayLike, *, structural: bool = False
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Weighted residuals (5 M,) and their Jacobian (5 M, 29) per unit of each parameter.

        ``structural=True`` gives the Jacobian of the model's structure instead:
        the direction terms differentiated as if the two axes coincided (their
        mean), i.e. at a perfect fit. A rotation of the base frame then has an
        exactly zero column, as it should; at a real fit it would only rotate
        the small residual cross products, which is no information about the arm.
        """
        v = self._check_x(x)
        m = self.n_locations
        p, z, dp, dz = kinematics(v, np.vstack((self.q0, self.q1)), self.beta_deg)
        assert dp is not None and dz is not None
        p0, p1, z0, z1 = p[:m], p[m:], z[:m], z[m:]
        t = _terms(v[INDEX_D], p0, p1, z0, z1)
        jac = np.empty((m, N_TERMS, N_PARAMETERS))
        u = p0 - p1
        unit = u / np.linalg.norm(u, axis=1, keepdims=True)
        jac[:, 0, :] = -np.einsum("mk,mkj->mj", unit, dp[:m] - dp[m:])
        jac[:, 0, INDEX_D] = 1.0
        if structural:
            mean = z0 + z1
            mean /= np.linalg.norm(mean, axis=1, keepdims=True)
            jac[:, 1, :] = 0.0  # second order at a perfect fit
            jac[:, 2:, :] = _cross(dz[:m] - dz[m:], mean[:, :, None])
        else:
            jac[:, 1, :] = -(
                np.einsum("mkj,mk->mj", dz[:m], z1) + np.einsum("mk,mkj->mj", z0, dz[m:])
            )
            jac[:, 2:, :] = _cross(dz[:m], z1[:, :, None]) + _cross(z0[:, :, None], dz[m:])
        sw = np.sqrt(self.weights)
        return (t * sw).ravel(), (jac * sw[None, :, None]).reshape(m * N_TERMS, N_PARAMETERS)

    def jacobian(self, x: ArrayLike) -> NDArray[np.float64]:
        return self.residuals_and_jacobian(x)[1]

    def reading_jacobian(self, x: ArrayLike) -> NDArray[np.float64]:
        """Derivatives (M, 5, 10) of the unweighted terms by the ten readings of each location.

        Columns 0–4 are hole 0's θ1…θ5, 5–9 hole 1's, per degree: what carries
        joint-reading noise into each term (``d/dθ_i = f_i · d/de_i``, Eq. 11).
        """
        v = self._check_x(x)
        m = self.n_locations
        p, z, dp, dz = kinematics(v, np.vstack((self.q0, self.q1)), self.beta_deg)
        assert dp is not None and dz is not None
        f = v[SLICE_F]
        dpq, dzq = dp[:, :, SLICE_E] * f, dz[:, :, SLICE_E] * f
        p0, p1, z0, z1 = p[:m], p[m:], z[:m], z[m:]
        u = p0 - p1
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        g = np.empty((m, N_TERMS, 2 * N_JOINTS))
        g[:, 0, :N_JOINTS] = -np.einsum("mk,mkj->mj", u, dpq[:m])
        g[:, 0, N_JOINTS:] = np.einsum("mk,mkj->mj", u, dpq[m:])
        g[:, 1, :N_JOINTS] = -np.einsum("mkj,mk->mj", dzq[:m], z1)
        g[:, 1, N_JOINTS:] = -np.einsum("mk,mkj->mj", z0, dzq[m:])
        g[:, 2:, :N_JOINTS] = _cross(dzq[:m], z1[:, :, None])
        g[:, 2:, N_JOINTS:] = _cross(z0[:, :, None], dzq[m:])
        return g


def terms_many(
    hole_distance: NDArray[np.float64], p: NDArray[np.float64], z: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Terms (P, M, 5) from tips and axes (P, 2M, 3): hole 0's readings first, then hole 1's."""
    m = p.shape[1] // 2
    u = p[:, :m] - p[:, m:]
    out = np.empty((p.shape[0], m, N_TERMS))
    out[:, :, 0] = hole_distance[:, None] - np.sqrt((u * u).sum(axis=2))
    z0, z1 = z[:, :m], z[:, m:]
    out[:, :, 1] = 1.0 - (z0 * z1).sum(axis=2)
    # z0 x z1 component by component (np.cross costs more than the rest together)
    ax, ay, az = z0[..., 0], z0[..., 1], z0[..., 2]
    bx, by, bz = z1[..., 0], z1[..., 1], z1[..., 2]
    out[:, :, 2] = ay * bz - az * by
    out[:, :, 3] = az * bx - ax * bz
    out[:, :, 4] = ax * by - ay * bx
    return out


def _terms(
    hole_distance: float,
    p0: NDArray[np.float64],
    p1: NDArray[np.float64],
    z0: NDArray[np.float64],
    z1: NDArray[np.float64],
) -> NDArray[np.float64]:
    out = np.empty((p0.shape[0], N_TERMS))
    out[:, 0] = hole_distance - np.linalg.norm(p0 - p1, axis=1)
    out[:, 1] = 1.0 - np.einsum("mk,mk->m", z0, z1)
    out[:, 2:] = _cross(z0, z1)
    return out


def hole_distance_errors(
    x: ArrayLike,
    q0: ArrayLike,
    q1: ArrayLike,
    hole_distance_mm: float,
    beta_deg: Sequence[float] = (0.0,) * N_JOINTS,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per location: |D − |p⁰ − p¹|| in mm and the angle between z⁰ and z¹ in degrees.

    The validation figures of the paper's Fig. 6 (D is the fixture's
    certified distance, not the model's).
    """
    v = np.asarray(x, dtype=np.float64)
    a0, a1 = check_readings("q0", q0), check_readings("q1", q1)
    m = a0.shape[0]
    p, z, _, _ = kinematics(v, np.vstack((a0, a1)), beta_deg, derivatives=False)
    dist = np.abs(hole_distance_mm - np.linalg.norm(p[:m] - p[m:], axis=1))
    cross = np.linalg.norm(_cross(z[:m], z[m:]), axis=1)
    dot = np.einsum("mk,mk->m", z[:m], z[m:])
    return dist, np.rad2deg(np.arctan2(cross, dot))
