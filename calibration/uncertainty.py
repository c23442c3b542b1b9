"""Every measured point with its standard uncertainty: the calibration's error budget, per point.

A point's error has three parts (DESIGN.md, "Measurement errors"), and this
module carries each to the point's tip (or ball contact) in the base frame:

* **the calibration**: the free parameters' covariance ``Σθ`` from the solve,
  through the point's parameter Jacobian ``G`` at its pose: ``G Σθ Gᵀ``. One
  calibration's error is the same for every point measured with it, so this
  part is *correlated* across points; it is kept as a factor ``G L``
  (``L Lᵀ = Σθ``) so that a fit through many points propagates it whole
  instead of averaging it away (:mod:`.propagation`);
* **the joint noise**: each joint's resolution (one count ``q``, variance
  ``q²/12``) and repeatability, per reading, through the joint Jacobian; the
  scatter of the point's own samples about their mean averages down with
  their number (``s²/n``);
* **the stylus ball**: where a ball radius moves the point from the ball's
  centre to its contact, the uncertainty of that radius along the stylus;
  one ball takes every point, so this part too is common to them all.

Held parameters carry no variance: ``d1`` and ``e1`` choose the base frame (a
rotation about and a shift along joint 1's axis that no fixture sees, and
that a part frame takes out), D is the fixture's certificate, and what the
analysis held is named in the file. Numbers are mm, degrees and the file's
units of each parameter (:data:`~.model.PARAMETER_UNITS`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from idcmm.calibration.model import (
    N_JOINTS,
    PARAMETER_NAMES,
    SLICE_E,
    SLICE_F,
    KinematicModel,
)
from idcmm.calibration.solver.cost import kinematics
from idcmm.calibration.solver.noise import NoiseModel

Array = NDArray[np.float64]

#: Standard uncertainty of a stylus ball's effective radius (mm) when none is given:
#: its form and size as a precision ball is made, 2 µm; a ball's certificate says better.
BALL_FORM_MM = 0.002

#: What a point carries instead of ``u_mm`` when its calibration holds no covariance.
NO_COVARIANCE = "no uncertainty: calibration has no covariance"


@dataclass(frozen=True)
class CalibrationCovariance:
    """What a calibration file says about its own error: the free parameters' covariance.

    ``free`` names the parameters the solve estimated (canonical order),
    ``covariance`` (K, K) their covariance in the file's units (mm, degrees,
    1), ``held`` every other parameter with why it was held, ``noise`` the
    joint noise model and seating scatter the solve was weighted with.
    """

    free: tuple[str, ...]
    covariance: Array
    held: Mapping[str, str]
    noise: NoiseModel

    def __post_init__(self) -> None:
        unknown = [n for n in (*self.free, *self.held) if n not in PARAMETER_NAMES]
        if unknown:
            raise ValueError(f"unknown parameter name(s): {', '.join(unknown)}")
        if len(set(self.free)) != len(self.free) or set(self.free) & set(self.held):
            raise ValueError("a parameter is named twice among `free` and `held`")
        cov = np.asarray(self.covariance, dtype=np.float64)
        k = len(self.free)
        if cov.shape != (k, k) or not np.all(np.isfinite(cov)):
            raise ValueError(f"`covariance` must be a finite ({k}, {k}) matrix, got {cov.shape}")
        scale = float(np.max(np.abs(np.diag(cov)), initial=0.0))
        if not np.allclose(cov, cov.T, rtol=1e-9, atol=1e-12 * scale):
            raise ValueError("`covariance` must be symmetric")
        if k and float(np.linalg.eigvalsh(cov)[0]) < -1e-9 * scale:
            raise ValueError("`covariance` must be positive semi-definite")
        cov = 0.5 * (cov + cov.T)
        cov.setflags(write=False)
        object.__setattr__(self, "covariance", cov)

    @property
    def index(self) -> NDArray[np.int64]:
        """Positions of ``free`` in the canonical 29-vector."""
        return np.array([PARAMETER_NAMES.index(n) for n in self.free], dtype=np.int64)

    def factor(self) -> Array:
        """``L`` (K, K) with ``L Lᵀ = covariance`` (eigen-decomposition: semi-definite is fine).

        Made once and kept (read-only): LAPACK's eigen-solver wakes OpenBLAS's
        threads, whose busy wait after each call would cost the daemon, which
        asks for it with every point, far more than the call itself.
        """
        kept = self.__dict__.get("_factor")
        if kept is None:
            w, v = np.linalg.eigh(self.covariance)
            kept = v * np.sqrt(np.clip(w, 0.0, None))
            kept.setflags(write=False)
            object.__setattr__(self, "_factor", kept)
        return kept

    def standard_uncertainty(self) -> dict[str, float]:
        """Each free parameter's standard uncertainty (file units)."""
        return {n: float(np.sqrt(self.covariance[i, i])) for i, n in enumerate(self.free)}

    def to_json(self) -> dict[str, Any]:
        """The calibration file's ``covariance`` section."""
        return {
            "parameters": list(self.free),
            "matrix": self.covariance.tolist(),
            "held": dict(self.held),
            "noise": self.noise.to_json(),
        }

    @classmethod
    def from_json(cls, doc: Mapping[str, Any]) -> CalibrationCovariance:
        """The inverse of :meth:`to_json`; ``ValueError`` saying what is wrong."""
        return cls(
            tuple(str(n) for n in doc["parameters"]),
            np.array(doc["matrix"], dtype=np.float64),
            {str(k): str(v) for k, v in dict(doc["held"]).items()},
            NoiseModel.from_json(doc["noise"]),
        )


def noise_as_weighted(base: NoiseModel, joint_noise: Mapping[str, Any]) -> NoiseModel:
    """``base`` (the arm's resolution, the seating) with the joint noise a solve weighted by.

    ``joint_noise`` is the solve's ``{"joint_deg": per-joint sd, "source": ...}``:
    the repeatability becomes what that sd leaves beyond the resolution, so
    each joint's combined sd is the solve's (never below one count's q/√12).
    """
    sd = np.asarray(joint_noise["joint_deg"], dtype=np.float64)
    rep = np.sqrt(np.clip(sd**2 - np.square(base.resolution_deg), 0.0, None))
    return base.with_repeatability(
        rep.tolist(), source=str(joint_noise.get("source", "the solve's"))
    )


def contact_jacobians(
    model: KinematicModel, joint_deg: ArrayLike, ball_radius_mm: float = 0.0
) -> tuple[Array, Array, Array, Array]:
    """Contact points, stylus directions and their derivatives, for readings (N, 5).

    The contact is the tip moved ``ball_radius_mm`` along the handle→tip
    stylus (from the ball's centre to where it touches a surface probed
    square on). Returns points (N, 3), stylus (N, 3), their derivatives by
    the 29 parameters (N, 3, 29, per file unit) and by the five readings
    (N, 3, 5, per degree: ``d/dθ_i = f_i · d/de_i``, Eq. 11).
    """
    q = np.atleast_2d(np.asarray(joint_deg, dtype=np.float64))
    if q.ndim != 2 or q.shape[1] != N_JOINTS:
        raise ValueError(f"`joint_deg` must have shape (N, {N_JOINTS}), got {q.shape}")
    x = model.to_vector()
    p, z, dp, dz = kinematics(x, q, model.beta_deg)
    assert dp is not None and dz is not None
    sign = model.stylus_sign
    point = p + (ball_radius_mm * sign) * z
    d_param = dp + (ball_radius_mm * sign) * dz
    return point, sign * z, d_param, d_param[:, :, SLICE_E] * x[SLICE_F]


def reading_variance(
    noise: NoiseModel,
    n: int,
    *,
    joint_std_deg: ArrayLike | None = None,
    samples: ArrayLike | None = None,
) -> Array:
    """Each reading's joint variances (n, 5), deg².

    Resolution² + repeatability² per reading, as the calibration's repeats
    measured them (each reading the mean of a still window, whose counts do
    not average away while the arm stands still); plus the sample scatter
    ``s`` of the reading's own window, which its ``samples`` average down:
    ``s² / samples``.
    """
    var = np.broadcast_to(noise.joint_variance_deg2(), (n, N_JOINTS)).copy()
    if joint_std_deg is not None:
        s = np.broadcast_to(np.asarray(joint_std_deg, dtype=np.float64), (n, N_JOINTS))
        k = np.broadcast_to(np.asarray(1 if samples is None else samples, dtype=np.float64), (n,))
        if np.any(k < 1):
            raise ValueError("`samples` must be at least 1")
        var += s**2 / k[:, None]
    return var


@dataclass(frozen=True)
class PointUncertainty:
    """Points with their error budget, in one frame (the base frame unless transformed).

    Two parts are common to many points and kept as factors, whose products
    ``F_i F_jᵀ`` are the covariance between any two points: the calibration's
    (``calibration_factor`` (N, 3, K), ``G L``) and the stylus ball's radius
    (``ball_factor`` (N, 3, 1): one ball takes every point, so an error of its
    radius moves each point along its own stylus by the same amount). The
    joints' part (``joints`` (N, 3, 3)) is each point's own.
    """

    points_mm: Array
    stylus: Array
    calibration_factor: Array
    ball_factor: Array
    joints: Array

    @property
    def n(self) -> int:
        return int(self.points_mm.shape[0])

    @staticmethod
    def _square(f: Array) -> Array:
        return f @ np.transpose(f, (0, 2, 1))

    @property
    def calibration(self) -> Array:
        """Each point's calibration part (N, 3, 3), mm²."""
        return self._square(self.calibration_factor)

    @property
    def ball(self) -> Array:
        """Each point's ball part (N, 3, 3), mm²."""
        return self._square(self.ball_factor)

    @property
    def common_factor(self) -> Array:
        """Every part shared between points, as one factor (N, 3, K + 1)."""
        return np.concatenate((self.calibration_factor, self.ball_factor), axis=2)

    @property
    def covariance(self) -> Array:
        """Each point's whole covariance (N, 3, 3), mm²."""
        return self._square(self.common_factor) + self.joints

    @property
    def u_mm(self) -> Array:
        """Per-axis standard uncertainties (N, 3), mm."""
        return np.sqrt(np.clip(np.diagonal(self.covariance, axis1=1, axis2=2), 0.0, None))

    def joint_covariance(self) -> Array:
        """The covariance of all points together (3N, 3N): the shared parts and each one's own."""
        f = self.common_factor.reshape(3 * self.n, -1)
        cov = f @ f.T
        for i in range(self.n):
            cov[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] += self.joints[i]
        return cov

    def transformed(self, rotation: ArrayLike, translation: ArrayLike) -> PointUncertainty:
        """The same points in another frame: ``R p + t`` (a part frame), covariances rotated."""
        r = np.asarray(rotation, dtype=np.float64)
        t = np.asarray(translation, dtype=np.float64)
        return PointUncertainty(
            self.points_mm @ r.T + t,
            self.stylus @ r.T,
            np.einsum("ij,njk->nik", r, self.calibration_factor),
            np.einsum("ij,njk->nik", r, self.ball_factor),
            r @ self.joints @ r.T,
        )

    def select(self, rows: ArrayLike) -> PointUncertainty:
        """A subset of the points (index array or boolean mask), budgets and correlations kept."""
        idx = np.asarray(rows)
        return PointUncertainty(
            self.points_mm[idx],
            self.stylus[idx],
            self.calibration_factor[idx],
            self.ball_factor[idx],
            self.joints[idx],
        )

    @classmethod
    def concatenate(cls, parts: Sequence[PointUncertainty]) -> PointUncertainty:
        """Points of one calibration and one ball taken in several sets, as one set."""
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))


_FIELDS = ("points_mm", "stylus", "calibration_factor", "ball_factor", "joints")


def point_uncertainty(
    model: KinematicModel,
    covariance: CalibrationCovariance,
    joint_deg: ArrayLike,
    *,
    joint_std_deg: ArrayLike | None = None,
    samples: ArrayLike | None = None,
    scatter_mm: ArrayLike | None = None,
    ball_radius_mm: float = 0.0,
    ball_form_mm: float = BALL_FORM_MM,
) -> PointUncertainty:
    """The points of readings (N, 5) under ``model`` with each part of their uncertainty.

    ``covariance`` is the calibration's (:class:`CalibrationCovariance`),
    ``joint_std_deg`` (N, 5) and ``samples`` (N,) each reading's window
    scatter and sample count, when known; a point file keeps the tip's 3-D
    scatter instead (``scatter_mm`` (N,), the root sum of squares of the
    per-axis standard deviations), which averages down the same way:
    ``scatter² / 3 / samples`` on each axis. With ``ball_radius_mm`` the points
    are the ball's contacts, and the radius's standard uncertainty
    (``ball_form_mm``: its form and size) adds along each point's stylus.
    """
    if ball_radius_mm < 0 or ball_form_mm < 0:
        raise ValueError("`ball_radius_mm` and `ball_form_mm` must not be negative")
    point, stylus, d_param, d_joint = contact_jacobians(model, joint_deg, ball_radius_mm)
    n = point.shape[0]
    factor = d_param[:, :, covariance.index] @ covariance.factor()
    var = reading_variance(covariance.noise, n, joint_std_deg=joint_std_deg, samples=samples)
    g = d_joint * np.sqrt(var)[:, None, :]
    joints = g @ np.transpose(g, (0, 2, 1))
    if scatter_mm is not None:
        k = np.broadcast_to(np.asarray(1 if samples is None else samples, dtype=np.float64), (n,))
        s2 = np.broadcast_to(np.asarray(scatter_mm, dtype=np.float64), (n,)) ** 2
        joints = joints + (s2 / (3.0 * k))[:, None, None] * np.eye(3)
    form = ball_form_mm if ball_radius_mm > 0 else 0.0
    return PointUncertainty(point, stylus, factor, (form * stylus)[:, :, None], joints)
