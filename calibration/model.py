"""The arm's kinematic model: the paper's standard Denavit–Hartenberg chain.

Sultan & Puthiyaveettil (2012), Eqs. 1–4 and 11. Joint ``i`` (1…5) has the
constants ``a_i`` (mm), ``alpha_i`` (deg), ``d_i`` (mm) and a linear correction
of its sensor reading, ``gamma_i = f_i * theta_i + e_i`` (Eq. 11, degrees); the
chain ``T = T_1 · … · T_5`` (Eq. 2, each ``T_i`` as Eq. 1) carries the stylus
frame, whose z column is the stylus axis (Eq. 3) and which holds the tip at
``h = (hx, hy, hz)`` (Eq. 4).

Two meanings of "axis" are kept apart on purpose. The *frame axis* is the
last frame's z column, as the paper and the calibration cost use it: its sign
depends on how the arm's DH convention points that frame (the paper's arm
holds the tip at hz = +134 mm, a 3DX's EEPROM at hz = −134 mm). The *stylus*
is what everything a user sees means by the axis: the unit vector from the
handle towards the tip (into the material when probing), on every arm, i.e.
the frame axis times the sign of ``hz``. :meth:`KinematicModel.tip_and_axis`
returns the former, :meth:`KinematicModel.tip_and_stylus` the latter (the
daemon publishes it).

One extension beyond the paper: joint ``i`` may carry ``beta_i`` (deg), a
rotation about the joint frame's y axis applied after Eq. 1
(``T_i = Eq.1 · Ry(beta_i)``). Real firmware keeps such an angle on the elbow
(Hayati's fix for nearly parallel axes); it is not one of the 29 unknowns.

Only the tip and the stylus axis are ever needed, so both paths below push the
two vectors backwards through the chain (``v ← R_i v + t_i``) instead of
multiplying 4×4 matrices: the batch path is a handful of numpy operations on
(N, 3) arrays, and the single-reading path is plain-Python arithmetic, because
numpy's per-call overhead dominates for one sample (the daemon's hot path).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from idcmm.calibration.uncertainty import CalibrationCovariance

N_JOINTS = 5

#: The paper's 29 unknowns in their one canonical order (lengths in mm,
#: angles in degrees, scales dimensionless). Solvers, files and reports agree
#: on this order.
PARAMETER_NAMES: tuple[str, ...] = (
    *(f"a{i}" for i in range(1, 6)),
    *(f"alpha{i}" for i in range(1, 6)),
    *(f"d{i}" for i in range(1, 6)),
    *(f"e{i}" for i in range(1, 6)),
    *(f"f{i}" for i in range(1, 6)),
    "hx",
    "hy",
    "hz",
    "D",
)
N_PARAMETERS = len(PARAMETER_NAMES)

#: Slices of the canonical vector, for code that works on whole groups.
SLICE_A = slice(0, 5)
SLICE_ALPHA = slice(5, 10)
SLICE_D = slice(10, 15)
SLICE_E = slice(15, 20)
SLICE_F = slice(20, 25)
SLICE_TIP = slice(25, 28)
INDEX_D = 28

#: Unit of each canonical parameter, for reports.
PARAMETER_UNITS: dict[str, str] = {
    name: "deg" if name.startswith(("alpha", "e")) else "" if name.startswith("f") else "mm"
    for name in PARAMETER_NAMES
}


def wrap_deg(angle: float) -> float:
    """An angle in the one convention reports use, (−180°, 180°]: 359.9 → −0.1, 270 → −90."""
    wrapped = math.fmod(angle, 360.0)
    if wrapped > 180.0:
        wrapped -= 360.0
    elif wrapped <= -180.0:
        wrapped += 360.0
    return wrapped


def reported_value(name: str, value: float) -> float:
    """A canonical parameter's value as reports show it: angles by :func:`wrap_deg`."""
    return wrap_deg(value) if PARAMETER_UNITS[name] == "deg" else value


@dataclass(frozen=True, slots=True)
class Joint:
    """Constants of one revolute joint, at the file's units (mm, degrees)."""

    a_mm: float
    alpha_deg: float
    d_mm: float
    offset_deg: float = 0.0
    scale: float = 1.0
    beta_deg: float = 0.0


def _as_batch(joint_deg: ArrayLike) -> NDArray[np.float64]:
    q = np.asarray(joint_deg, dtype=np.float64)
    if q.ndim == 1:
        q = q[np.newaxis, :]
    if q.ndim != 2 or q.shape[1] != N_JOINTS:
        raise ValueError(
            f"`joint_deg` must have shape (N, {N_JOINTS}) or ({N_JOINTS},), got {q.shape}"
        )
    return q


def _constant_rotations(
    alpha_rad: NDArray[np.float64], beta_rad: NDArray[np.float64]
) -> NDArray[np.float64]:
    """RotX(alpha) · RotY(beta) for each joint: the part of R_i that is not RotZ(gamma)."""
    ca, sa = np.cos(alpha_rad), np.sin(alpha_rad)
    cb, sb = np.cos(beta_rad), np.sin(beta_rad)
    zero = np.zeros_like(ca)
    one = np.ones_like(ca)
    rx = np.array([[one, zero, zero], [zero, ca, -sa], [zero, sa, ca]])
    ry = np.array([[cb, zero, sb], [zero, one, zero], [-sb, zero, cb]])
    # (3, 3, ...) -> (..., 3, 3)
    rx = np.moveaxis(rx, (0, 1), (-2, -1))
    ry = np.moveaxis(ry, (0, 1), (-2, -1))
    return rx @ ry


def forward(
    a_mm: NDArray[np.float64],
    alpha_deg: NDArray[np.float64],
    d_mm: NDArray[np.float64],
    offset_deg: NDArray[np.float64],
    scale: NDArray[np.float64],
    beta_deg: NDArray[np.float64],
    tip_mm: NDArray[np.float64],
    joint_deg: NDArray[np.float64],
    axis_sign: float = 1.0,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Tip (N, 3) and unit frame axis times ``axis_sign`` (N, 3) for readings ``joint_deg`` (N, 5).

    The numerical core behind :meth:`KinematicModel.tip_and_axis`, exposed so
    that solvers can evaluate many parameter sets without building models.
    """
    q = _as_batch(joint_deg)
    gamma = np.deg2rad(q * scale + offset_deg)  # Eq. 11
    cg, sg = np.cos(gamma), np.sin(gamma)
    c = _constant_rotations(np.deg2rad(alpha_deg), np.deg2rad(beta_deg))
    n = q.shape[0]
    p = np.broadcast_to(np.asarray(tip_mm, dtype=np.float64), (n, 3))
    z = np.broadcast_to(np.array([0.0, 0.0, axis_sign]), (n, 3))
    for i in range(N_JOINTS - 1, -1, -1):
        ci = c[i]
        wp = p @ ci.T
        wz = z @ ci.T
        cgi, sgi = cg[:, i], sg[:, i]
        p = np.stack(
            (
                cgi * wp[:, 0] - sgi * wp[:, 1] + a_mm[i] * cgi,
                sgi * wp[:, 0] + cgi * wp[:, 1] + a_mm[i] * sgi,
                wp[:, 2] + d_mm[i],
            ),
            axis=1,
        )
        z = np.stack(
            (cgi * wz[:, 0] - sgi * wz[:, 1], sgi * wz[:, 0] + cgi * wz[:, 1], wz[:, 2]),
            axis=1,
        )
    return p, z


@dataclass(frozen=True)
class KinematicModel:
    """A calibrated (or nominal) arm: five joints, a stylus tip and the fixture's D.

    Immutable: a reload builds a new model and swaps the reference, so a reader
    on another thread always sees one complete model.
    """

    joints: tuple[Joint, ...]
    tip_mm: tuple[float, float, float]
    hole_distance_mm: float
    arm: dict[str, Any] | None = None
    provenance: dict[str, Any] | None = None
    #: What the calibration knows of its own error (the solve's covariance), if anything.
    covariance: CalibrationCovariance | None = field(default=None, repr=False, compare=False)
    _fast: tuple[Any, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.joints) != N_JOINTS:
            raise ValueError(f"a model has {N_JOINTS} joints, got {len(self.joints)}")
        if len(self.tip_mm) != 3:
            raise ValueError(f"`tip_mm` must have 3 components, got {len(self.tip_mm)}")
        values = [*self.to_vector(), *(j.beta_deg for j in self.joints)]
        if not all(math.isfinite(v) for v in values):
            raise ValueError("every model parameter must be finite")
        if any(j.scale <= 0 for j in self.joints):
            raise ValueError("every joint `scale` must be positive")
        object.__setattr__(self, "_fast", self._fast_constants())

    # ----------------------------------------------------------------- vector form
    @classmethod
    def from_vector(
        cls,
        x: ArrayLike,
        *,
        beta_deg: Sequence[float] | None = None,
        arm: dict[str, Any] | None = None,
        provenance: dict[str, Any] | None = None,
        covariance: CalibrationCovariance | None = None,
    ) -> KinematicModel:
        """Build a model from the 29 canonical unknowns (:data:`PARAMETER_NAMES`)."""
        v = np.asarray(x, dtype=np.float64)
        if v.shape != (N_PARAMETERS,):
            raise ValueError(f"`x` must have shape ({N_PARAMETERS},), got {v.shape}")
        betas = tuple(beta_deg) if beta_deg is not None else (0.0,) * N_JOINTS
        if len(betas) != N_JOINTS:
            raise ValueError(f"`beta_deg` must have {N_JOINTS} values, got {len(betas)}")
        joints = tuple(
            Joint(
                a_mm=float(v[SLICE_A][i]),
                alpha_deg=float(v[SLICE_ALPHA][i]),
                d_mm=float(v[SLICE_D][i]),
                offset_deg=float(v[SLICE_E][i]),
                scale=float(v[SLICE_F][i]),
                beta_deg=float(betas[i]),
            )
            for i in range(N_JOINTS)
        )
        tip = (float(v[25]), float(v[26]), float(v[27]))
        return cls(
            joints, tip, float(v[INDEX_D]), arm=arm, provenance=provenance, covariance=covariance
        )

    def to_vector(self) -> NDArray[np.float64]:
        """The 29 canonical unknowns, in :data:`PARAMETER_NAMES` order."""
        j = self.joints
        return np.array(
            [
                *(x.a_mm for x in j),
                *(x.alpha_deg for x in j),
                *(x.d_mm for x in j),
                *(x.offset_deg for x in j),
                *(x.scale for x in j),
                *self.tip_mm,
                self.hole_distance_mm,
            ],
            dtype=np.float64,
        )

    @property
    def beta_deg(self) -> tuple[float, ...]:
        return tuple(j.beta_deg for j in self.joints)

    def replace(self, **changes: Any) -> KinematicModel:
        """A copy with some fields changed (``arm``, ``provenance``, ``hole_distance_mm``…).

        New joints or a new tip leave the copy without the covariance, which
        described the old numbers, unless one is given.
        """
        fields: dict[str, Any] = {
            "joints": self.joints,
            "tip_mm": self.tip_mm,
            "hole_distance_mm": self.hole_distance_mm,
            "arm": self.arm,
            "provenance": self.provenance,
            "covariance": self.covariance,
        }
        if "joints" in changes or "tip_mm" in changes:
            fields["covariance"] = None
        fields.update(changes)
        return KinematicModel(**fields)

    # ------------------------------------------------------------------- kinematics
    @property
    def stylus_sign(self) -> float:
        """+1 when the frame axis points from the handle to the tip (``hz`` ≥ 0), else −1."""
        return 1.0 if self.tip_mm[2] >= 0.0 else -1.0

    def tip_and_axis(self, joint_deg: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Tip positions (N, 3) in mm and unit frame axes z (N, 3) in the base frame.

        ``joint_deg`` holds sensor readings θ (before the Eq. 11 correction), of
        shape (N, 5) or (5,); the result is always two-dimensional. The axis is
        the last frame's z column (the calibration cost's); for the handle→tip
        direction use :meth:`tip_and_stylus`.
        """
        return self._batch(joint_deg, 1.0)

    def tip_and_stylus(
        self, joint_deg: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Tip positions (N, 3) in mm and unit handle→tip stylus directions (N, 3)."""
        return self._batch(joint_deg, self.stylus_sign)

    def stylus_frames(
        self, joint_deg: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Rotation (N, 3, 3) and origin (N, 3, mm) of the last frame at each reading.

        The tip is affine in ``tip_mm`` (``R h + p``), so the chain evaluated with
        the tip at the origin and at the three unit vectors gives ``p`` and the
        columns of ``R`` exactly: what a pivot needs to estimate a new tip.
        """
        q = _as_batch(joint_deg)
        units = ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
        probes = [self.replace(tip_mm=t).tip_and_axis(q)[0] for t in units]
        origin = probes[0]
        rotation = np.stack([probes[k] - origin for k in (1, 2, 3)], axis=2)
        return rotation, origin

    def _batch(
        self, joint_deg: ArrayLike, axis_sign: float
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        j = self.joints
        return forward(
            np.array([x.a_mm for x in j]),
            np.array([x.alpha_deg for x in j]),
            np.array([x.d_mm for x in j]),
            np.array([x.offset_deg for x in j]),
            np.array([x.scale for x in j]),
            np.array([x.beta_deg for x in j]),
            np.array(self.tip_mm),
            _as_batch(joint_deg),
            axis_sign,
        )

    def _fast_constants(self) -> tuple[Any, ...]:
        rows = []
        for jt in reversed(self.joints):
            ca, sa = math.cos(math.radians(jt.alpha_deg)), math.sin(math.radians(jt.alpha_deg))
            cb, sb = math.cos(math.radians(jt.beta_deg)), math.sin(math.radians(jt.beta_deg))
            # C = RotX(alpha) · RotY(beta), row by row.
            c = (cb, 0.0, sb, sa * sb, ca, -sa * cb, -ca * sb, sa, ca * cb)
            rows.append(
                (
                    *c,
                    jt.a_mm,
                    jt.d_mm,
                    jt.scale * math.pi / 180.0,
                    jt.offset_deg * math.pi / 180.0,
                )
            )
        return tuple(rows)

    def tip_and_axis_one(
        self, joint_deg: Sequence[float]
    ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """One reading's tip and frame axis as plain tuples.

        Agrees with :meth:`tip_and_axis` to 1e-12; about ten times faster for a
        single reading because it never touches numpy.
        """
        return self._one(joint_deg, 1.0)

    def tip_and_stylus_one(
        self, joint_deg: Sequence[float]
    ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """One reading's tip and handle→tip stylus direction: the daemon's per-packet path."""
        return self._one(joint_deg, self.stylus_sign)

    def _one(
        self, joint_deg: Sequence[float], axis_sign: float
    ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        cos, sin = math.cos, math.sin
        px, py, pz = self.tip_mm
        zx, zy, zz = 0.0, 0.0, axis_sign
        i = N_JOINTS
        for c00, c01, c02, c10, c11, c12, c20, c21, c22, a, d, f, e in self._fast:
            i -= 1
            g = joint_deg[i] * f + e
            cg, sg = cos(g), sin(g)
            wx = c00 * px + c01 * py + c02 * pz
            wy = c10 * px + c11 * py + c12 * pz
            wz = c20 * px + c21 * py + c22 * pz
            px, py, pz = cg * wx - sg * wy + a * cg, sg * wx + cg * wy + a * sg, wz + d
            wx = c00 * zx + c01 * zy + c02 * zz
            wy = c10 * zx + c11 * zy + c12 * zz
            wz = c20 * zx + c21 * zy + c22 * zz
            zx, zy, zz = cg * wx - sg * wy, sg * wx + cg * wy, wz
        return (px, py, pz), (zx, zy, zz)

    def digest(self) -> str:
        """A short stable fingerprint of the numbers that affect measurements."""
        numbers = [*self.to_vector().tolist(), *self.beta_deg]
        blob = json.dumps([repr(float(v)) for v in numbers]).encode()
        return hashlib.sha256(blob).hexdigest()[:16]
