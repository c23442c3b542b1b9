"""Geometry of digitised points: part frames, feature fits and the pivot, with no I/O.

Everything here takes points in mm as (N, 3) arrays and returns plain
results; the commands that read files and talk to the daemon live in
``idcmm.daemon``.

* Frames: :func:`frame_321` (a plane, a line, an origin point: the classic
  3-2-1 alignment) and :func:`frame_3point` give the 4×4 transform from
  base-frame mm to part-frame mm.
* Fits: :func:`fit_plane`, :func:`fit_line`, :func:`fit_circle`,
  :func:`fit_sphere`, :func:`fit_cylinder` minimise orthogonal distances (the
  plane and the line in closed form, the others by Gauss–Newton from an
  algebraic start). Each returns a :class:`Fit`: its parameters, the signed
  residuals, RMS, form error (max − min residual) and the standard
  uncertainties of its parameters from the residual variance and the
  Jacobian, ``σ² (JᵀJ)⁻¹`` with ``σ² = Σr² / (n − p)``.
* :func:`pivot` estimates a stylus tip from wrist poses swung about a fixed
  seat: ``R_i h + p_i = c`` for every reading, linear least squares in the
  tip ``h`` (stylus frame) and the seat ``c`` (base frame).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

Array = NDArray[np.float64]

#: The fewest points that determine each shape (one more is needed for an RMS).
MIN_POINTS = {"plane": 3, "line": 2, "circle": 3, "sphere": 4, "cylinder": 5}


#: The least distance between the points that fix a frame's direction (3-point: the X
#: point from the origin, the XY point from the X axis; 3-2-1: the plane's and the line's
#: extent). A digitised point is good to about 0.1 mm, so 5 mm still leaves a direction
#: good to about a degree; the farther apart, the better.
MIN_SEPARATION_MM = 5.0


class GeometryError(ValueError):
    """Points that do not determine what was asked (too few, collinear, no tilt)."""


class BallRadiusError(GeometryError):
    """A ball compensation that leaves no surface: the ball is larger than the feature."""


def _points(points: ArrayLike, kind: str, name: str = "points") -> Array:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise GeometryError(f"`{name}` must have shape (N, 3), got {p.shape}")
    need = MIN_POINTS.get(kind, 1)
    if len(p) < need:
        raise GeometryError(f"a {kind} needs at least {need} points, got {len(p)}")
    if not np.all(np.isfinite(p)):
        raise GeometryError(f"`{name}` holds a value that is not a finite number")
    return p


def _unit(v: ArrayLike) -> Array:
    v = np.asarray(v, dtype=np.float64)
    n = float(np.linalg.norm(v))
    if n == 0.0:
        raise GeometryError("a direction of zero length")
    return v / n


def perpendicular_basis(axis: Array) -> tuple[Array, Array]:
    """Two unit vectors perpendicular to ``axis`` and to each other (right-handed)."""
    a = _unit(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = _unit(np.cross(a, helper))
    return u, np.cross(a, u)


# -------------------------------------------------------------------------- fits
@dataclass(frozen=True)
class Fit:
    """A fitted feature: what it is, where, how well the points agree with it."""

    kind: str
    #: The shape's parameters (mm, unit vectors), e.g. ``centre_mm``, ``radius_mm``.
    params: dict[str, Any]
    #: Signed orthogonal distance of each point from the shape, mm (a line's are ≥ 0).
    residuals_mm: Array
    #: Standard uncertainties of the parameters (``radius_mm``, ``centre_mm`` per axis…).
    uncertainty: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.residuals_mm)

    @property
    def rms_mm(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_mm**2)))

    @property
    def form_mm(self) -> float:
        """Max − min residual: flatness, roundness, sphericity, cylindricity.

        A line's residuals are distances, so its form error is the diameter of
        the cylinder about the line that holds every point: twice the largest.
        """
        r = self.residuals_mm
        return float(2 * r.max()) if self.kind == "line" else float(r.max() - r.min())

    def to_json(self) -> dict[str, Any]:
        def plain(v: Any) -> Any:
            """Lists for arrays, None for an undetermined (NaN) uncertainty: valid JSON."""
            if isinstance(v, np.ndarray | tuple):
                return [plain(x) for x in np.asarray(v).tolist()]
            if isinstance(v, float | np.floating) and not math.isfinite(v):
                return None
            return float(v) if isinstance(v, np.floating) else v

        return {
            "kind": self.kind,
            **{k: plain(v) for k, v in self.params.items()},
            "n": self.n,
            "rms_mm": self.rms_mm,
            "form_mm": self.form_mm,
            "residual_min_mm": float(self.residuals_mm.min()),
            "residual_max_mm": float(self.residuals_mm.max()),
            "uncertainty": {k: plain(v) for k, v in self.uncertainty.items()},
        }


def _sigma2(residuals: Array, n_params: int) -> float:
    dof = len(residuals) - n_params
    return float(residuals @ residuals / dof) if dof > 0 else math.nan


def _covariance(jac: Array, residuals: Array) -> Array:
    """σ² (JᵀJ)⁻¹, the parameters' covariance at the optimum."""
    return _sigma2(residuals, jac.shape[1]) * np.linalg.pinv(jac.T @ jac)


def fit_plane(points: ArrayLike) -> Fit:
    """Plane of least orthogonal distances: through the centroid, normal = least variance.

    Residuals are positive on the normal's side. The normal's sign is arbitrary
    here; :func:`orient` turns it against the stylus (out of the material).
    Uncertainties: ``offset_mm`` along the normal at the centroid, ``tilt_deg``
    of the normal (the larger of its two directions).
    """
    p = _points(points, "plane")
    c = p.mean(axis=0)
    _, s, vt = np.linalg.svd(p - c, full_matrices=False)
    if s[1] <= 1e-9 * max(s[0], 1.0):
        raise GeometryError("the plane's points are collinear: they do not span a plane")
    normal = vt[2]
    r = (p - c) @ normal
    # J = [1, a_i, b_i] for offset and two small tilts (a, b: in-plane coordinates)
    jac = np.column_stack((np.ones(len(p)), (p - c) @ vt[0], (p - c) @ vt[1]))
    cov = _covariance(jac, r)
    tilt = math.sqrt(max(np.linalg.eigvalsh(cov[1:, 1:]).max(), 0.0))
    return Fit(
        "plane",
        {"point_mm": c, "normal": normal},
        r,
        {"offset_mm": math.sqrt(cov[0, 0]), "tilt_deg": math.degrees(tilt)},
    )


def orient(fit: Fit, axes: ArrayLike) -> Fit:
    """A plane whose normal points against the mean stylus direction (out of the material)."""
    mean = np.asarray(axes, dtype=np.float64).reshape(-1, 3).mean(axis=0)
    normal = fit.params["normal"]
    if float(normal @ mean) <= 0.0:
        return fit
    return Fit(fit.kind, {**fit.params, "normal": -normal}, -fit.residuals_mm, fit.uncertainty)


def fit_line(points: ArrayLike) -> Fit:
    """Line of least orthogonal distances, directed from the first point towards the last.

    Uncertainties: ``offset_mm`` of the line across itself at the centroid,
    ``tilt_deg`` of its direction.
    """
    p = _points(points, "line")
    c = p.mean(axis=0)
    _, s, vt = np.linalg.svd(p - c, full_matrices=False)
    if s[0] <= 1e-9:
        raise GeometryError("the line's points all coincide: they give no direction")
    d = vt[0] if float((p[-1] - p[0]) @ vt[0]) >= 0.0 else -vt[0]
    t = (p - c) @ d
    perp = (p - c) - np.outer(t, d)
    r = np.linalg.norm(perp, axis=1)
    # two perpendicular directions: per direction the residual is linear in (offset, tilt)
    u, v = perpendicular_basis(d)
    sigma = math.sqrt(_sigma2(np.concatenate([perp @ u, perp @ v]), 4))
    unc = {
        "offset_mm": sigma / math.sqrt(len(p)),
        "tilt_deg": math.degrees(sigma / math.sqrt(float(t @ t))),
    }
    return Fit("line", {"point_mm": c, "direction": d}, r, unc)


def _gauss_newton(fun: Any, x0: Array) -> tuple[Array, Array, Array]:
    """Least squares from ``x0``; returns the optimum, its residuals and Jacobian."""
    res = least_squares(fun, x0, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    return res.x, res.fun, res.jac


def _sphere_start(p: Array) -> Array:
    """Algebraic sphere (|x|² = 2c·x + k, linear): a start for the geometric fit."""
    a = np.column_stack((2 * p, np.ones(len(p))))
    sol, *_ = np.linalg.lstsq(a, (p * p).sum(axis=1), rcond=None)
    c = sol[:3]
    return np.array([*c, math.sqrt(max(sol[3] + c @ c, 0.0))])


def fit_sphere(points: ArrayLike, ball_radius_mm: float = 0.0, *, inside: bool = False) -> Fit:
    """Sphere of least orthogonal distances (residual = distance from centre − radius).

    The points are ball centres when a ball stylus took them: on a ball (the
    default) the surface lies ``ball_radius_mm`` inside the fitted sphere, in
    a spherical socket (``inside``) outside it. ``radius_mm``/``diameter_mm``
    are the surface's, ``fitted_radius_mm`` that of the points.
    """
    p = _points(points, "sphere")
    x0 = _sphere_start(p)
    if not np.all(np.isfinite(x0)) or x0[3] <= 0.0:
        raise GeometryError("the points do not determine a sphere (coplanar?)")

    def fun(x: Array) -> Array:
        return np.linalg.norm(p - x[:3], axis=1) - x[3]

    x, r, jac = _gauss_newton(fun, x0)
    cov = _covariance(jac, r)
    if not np.all(np.isfinite(cov)) or np.linalg.matrix_rank(jac) < 4:
        raise GeometryError("the points do not determine a sphere (coplanar?)")
    surface = _surface_radius("sphere", x[3], ball_radius_mm, inside)
    return Fit(
        "sphere",
        {
            "centre_mm": x[:3],
            "radius_mm": surface,
            "diameter_mm": 2 * surface,
            "fitted_radius_mm": x[3],
            "ball_radius_mm": ball_radius_mm,
        },
        r,
        {
            "centre_mm": np.sqrt(np.diag(cov)[:3]),
            "radius_mm": math.sqrt(cov[3, 3]),
            "diameter_mm": 2 * math.sqrt(cov[3, 3]),
        },
    )


def _surface_radius(kind: str, fitted_mm: float, ball_radius_mm: float, inside: bool) -> float:
    """The surface's radius from the ball centres' (``fitted_mm``); refuses a ball that
    could not have touched the surface from outside (it is larger than the feature)."""
    if not math.isfinite(ball_radius_mm) or ball_radius_mm < 0:
        raise BallRadiusError(
            f"the ball radius must be a finite distance >= 0, got {ball_radius_mm}"
        )
    if inside:
        return fitted_mm + ball_radius_mm
    if ball_radius_mm >= fitted_mm:
        raise BallRadiusError(
            f"a ball of radius {ball_radius_mm:g} mm cannot have touched a {kind} whose ball "
            f"centres lie on a radius of {fitted_mm:.3f} mm (the ball is larger than the "
            "feature); check --ball-radius, or --inside for a bore or socket"
        )
    return fitted_mm - ball_radius_mm


def _circle_2d(uv: Array) -> tuple[Array, Array, Array]:
    """Geometric circle fit in the plane from an algebraic start: (a, b, R)."""
    a = np.column_stack((2 * uv, np.ones(len(uv))))
    sol, *_ = np.linalg.lstsq(a, (uv * uv).sum(axis=1), rcond=None)
    x0 = np.array([sol[0], sol[1], math.sqrt(max(sol[2] + sol[:2] @ sol[:2], 0.0))])

    def fun(x: Array) -> Array:
        return np.linalg.norm(uv - x[:2], axis=1) - x[2]

    return _gauss_newton(fun, x0)


def fit_circle(points: ArrayLike, ball_radius_mm: float = 0.0, *, inside: bool = False) -> Fit:
    """Circle in 3D: the plane of least orthogonal distances, then the circle in it.

    Residuals are radial (in the plane); the points' distance from the plane is
    reported as ``flatness_mm`` (max − min). With a ball stylus, a boss's
    surface lies ``ball_radius_mm`` inside the fitted circle, a bore's
    (``inside``) outside it.
    """
    p = _points(points, "circle")
    plane = fit_plane(p)
    c, normal = plane.params["point_mm"], plane.params["normal"]
    u, v = perpendicular_basis(normal)
    uv = np.column_stack(((p - c) @ u, (p - c) @ v))
    x, r, jac = _circle_2d(uv)
    cov = _covariance(jac, r)
    surface = _surface_radius("circle", x[2], ball_radius_mm, inside)
    return Fit(
        "circle",
        {
            "centre_mm": c + x[0] * u + x[1] * v,
            "normal": normal,
            "radius_mm": surface,
            "diameter_mm": 2 * surface,
            "fitted_radius_mm": x[2],
            "ball_radius_mm": ball_radius_mm,
            "flatness_mm": plane.form_mm,
        },
        r,
        {
            "centre_mm": math.sqrt(max(cov[0, 0], cov[1, 1])),
            "radius_mm": math.sqrt(cov[2, 2]),
            "diameter_mm": 2 * math.sqrt(cov[2, 2]),
        },
    )


def fit_cylinder(points: ArrayLike, ball_radius_mm: float = 0.0, *, inside: bool = False) -> Fit:
    """Cylinder of least orthogonal distances (residual = distance from axis − radius).

    The axis is sought from each of the points' three principal directions and
    the best fit kept, so both long shafts and short wide bores converge. The
    axis is reported through the point nearest the points' centroid, directed
    along the first principal direction it started from.
    """
    p = _points(points, "cylinder")
    c = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c, full_matrices=False)
    best: tuple[float, Array, Array, Array, Array, Array] | None = None
    for d0 in vt:
        u, v = perpendicular_basis(d0)
        # start: the circle of the points projected along d0
        uv = np.column_stack(((p - c) @ u, (p - c) @ v))
        try:
            (a, b, radius), _, _ = _circle_2d(uv)
        except (ValueError, np.linalg.LinAlgError):
            continue

        def fun(x: Array, d0: Array = d0, u: Array = u, v: Array = v) -> Array:
            d = _unit(d0 + x[2] * u + x[3] * v)
            q = p - (c + x[0] * u + x[1] * v)
            return np.linalg.norm(q - np.outer(q @ d, d), axis=1) - x[4]

        x, r, jac = _gauss_newton(fun, np.array([a, b, 0.0, 0.0, radius]))
        cost = float(r @ r)
        if best is None or cost < best[0]:
            best = (cost, x, r, jac, d0, np.stack((u, v)))
    if best is None:
        raise GeometryError("the points do not determine a cylinder")
    _, x, r, jac, d0, (u, v) = best
    d = _unit(d0 + x[2] * u + x[3] * v)
    axis_point = c + x[0] * u + x[1] * v
    axis_point = axis_point + ((c - axis_point) @ d) * d
    cov = _covariance(jac, r)
    surface = _surface_radius("cylinder", x[4], ball_radius_mm, inside)
    return Fit(
        "cylinder",
        {
            "point_mm": axis_point,
            "direction": d,
            "radius_mm": surface,
            "diameter_mm": 2 * surface,
            "fitted_radius_mm": x[4],
            "ball_radius_mm": ball_radius_mm,
        },
        r,
        {
            "point_mm": math.sqrt(max(cov[0, 0], cov[1, 1])),
            "tilt_deg": math.degrees(math.sqrt(max(cov[2, 2], cov[3, 3]))),
            "radius_mm": math.sqrt(cov[4, 4]),
            "diameter_mm": 2 * math.sqrt(cov[4, 4]),
        },
    )


FITS = {
    "plane": fit_plane,
    "line": fit_line,
    "circle": fit_circle,
    "sphere": fit_sphere,
    "cylinder": fit_cylinder,
}
#: The fits whose size a ball changes: ``fit(points, ball_radius_mm, inside=...)``.
SIZED_FITS = {"circle": fit_circle, "sphere": fit_sphere, "cylinder": fit_cylinder}


def offset_plane(fit: Fit, distance_mm: float) -> Fit:
    """The plane moved ``distance_mm`` along its normal (ball centres → contact surface)."""
    params = {**fit.params, "point_mm": fit.params["point_mm"] + distance_mm * fit.params["normal"]}
    return Fit(fit.kind, params, fit.residuals_mm, fit.uncertainty)


# ------------------------------------------------------------------------ frames
@dataclass(frozen=True)
class Frame:
    """A part coordinate system: ``matrix`` maps base-frame mm to part-frame mm."""

    matrix: Array  # (4, 4)
    fits: dict[str, Fit] = field(default_factory=dict)

    @property
    def rotation(self) -> Array:
        return self.matrix[:3, :3]

    @property
    def origin_mm(self) -> Array:
        """The part origin in the base frame."""
        return -self.rotation.T @ self.matrix[:3, 3]

    def apply(self, points: ArrayLike) -> Array:
        """Base-frame points (N, 3) in part coordinates."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return p @ self.rotation.T + self.matrix[:3, 3]

    def apply_direction(self, directions: ArrayLike) -> Array:
        """Base-frame directions (N, 3) in part axes (rotation only)."""
        return np.asarray(directions, dtype=np.float64).reshape(-1, 3) @ self.rotation.T


def frame_from_axes(x: Array, y: Array, z: Array, origin: Array) -> Array:
    """The 4×4 base→part transform of an orthonormal right-handed triad at ``origin``."""
    m = np.eye(4)
    m[:3, :3] = np.stack((x, y, z))
    m[:3, 3] = -m[:3, :3] @ origin
    return m


def frame_321(
    plane_mm: ArrayLike,
    plane_axes: ArrayLike,
    line_mm: ArrayLike,
    origin_mm: ArrayLike,
) -> Frame:
    """3-2-1 alignment: a primary plane, a secondary line, a tertiary point.

    Z is the plane's normal, pointing against the mean stylus direction of the
    plane points (out of the material); X runs along the line's points
    projected onto the plane, from its first point towards its last; Y = Z × X.
    The origin is where the plane, the plane through the line perpendicular to
    the first (normal Y), and the plane through the origin points' mean
    perpendicular to X meet.
    """
    plane = orient(fit_plane(plane_mm), plane_axes)
    _require_extent(plane_mm, "plane", "the plane's points", in_plane=True)
    z = plane.params["normal"]
    line_pts = _points(line_mm, "line", "line_mm")
    projected = line_pts - np.outer((line_pts - plane.params["point_mm"]) @ z, z)
    _require_extent(projected, "line", "the line's points, seen on the plane")
    line = fit_line(projected)
    x = _unit(line.params["direction"] - (line.params["direction"] @ z) * z)
    if abs(float(line.params["direction"] @ z)) > math.cos(math.radians(1.0)):
        raise GeometryError("the line is (nearly) perpendicular to the plane: it gives no X")
    y = np.cross(z, x)
    o = _points(origin_mm, "point", "origin_mm").mean(axis=0)
    origin = x * (x @ o) + y * (y @ line.params["point_mm"]) + z * (z @ plane.params["point_mm"])
    return Frame(frame_from_axes(x, y, z, origin), {"plane": plane, "line": fit_line(line_pts)})


def _require_extent(points: ArrayLike, kind: str, what: str, *, in_plane: bool = False) -> None:
    """Refuse points that span less than :data:`MIN_SEPARATION_MM` along their main direction
    (and, ``in_plane``, across it too): the direction they give would be noise."""
    p = _points(points, kind)
    centred = p - p.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    spans = [float(np.ptp(centred @ v)) for v in vt[: 2 if in_plane else 1]]
    if min(spans) < MIN_SEPARATION_MM:
        across = " across it" if in_plane and spans[0] >= MIN_SEPARATION_MM else ""
        raise GeometryError(
            f"{what} span {min(spans):.3f} mm{across}; at least {MIN_SEPARATION_MM:g} mm is "
            f"needed for a {kind} that fixes a direction (spread them farther apart)"
        )


def frame_3point(origin_mm: ArrayLike, x_mm: ArrayLike, xy_mm: ArrayLike) -> Frame:
    """Origin at O, X towards the X point, the XY point on the +Y side of the XY plane."""
    o = _points(origin_mm, "point", "origin_mm").mean(axis=0)
    xp = _points(x_mm, "point", "x_mm").mean(axis=0)
    xyp = _points(xy_mm, "point", "xy_mm").mean(axis=0)
    gap = float(np.linalg.norm(xp - o))
    if gap < MIN_SEPARATION_MM:
        raise GeometryError(
            f"the X point is {gap:.3f} mm from the origin; at least {MIN_SEPARATION_MM:g} mm "
            "is needed for a direction (the farther, the better)"
        )
    x = _unit(xp - o)
    zv = np.cross(x, xyp - o)
    off_axis = float(np.linalg.norm(zv))  # the XY point's distance from the X axis
    if off_axis < MIN_SEPARATION_MM:
        raise GeometryError(
            f"the XY point is {off_axis:.3f} mm from the X axis; at least "
            f"{MIN_SEPARATION_MM:g} mm is needed for the XY plane (the farther, the better)"
        )
    z = _unit(zv)
    return Frame(frame_from_axes(x, np.cross(z, x), z, o))


# ------------------------------------------------------------------------- pivot
@dataclass(frozen=True)
class Pivot:
    """A stylus tip from a pivot: in the stylus frame and the seat in the base frame."""

    tip_mm: Array  # (3,) in the last frame of the arm
    seat_mm: Array  # (3,) base frame
    residuals_mm: Array  # (N,) distance of each reading's tip from the seat
    spread_deg: float  # the narrower of the two tilt ranges
    tip_uncertainty_mm: Array  # (3,)

    @property
    def rms_mm(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_mm**2)))

    @property
    def max_mm(self) -> float:
        return float(self.residuals_mm.max())


def tilt_spread_deg(directions: ArrayLike) -> float:
    """How far the stylus swung: the narrower of its two principal tilt ranges, degrees.

    Each direction is taken as two tilt angles about the mean direction; the
    ranges (max − min) along the principal directions of those tilts are
    measured and the smaller returned. A swing in one plane only leaves the tip
    undetermined along the swing's axis, so it scores (nearly) zero.
    """
    a = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    mean = _unit(a.mean(axis=0))
    u, v = perpendicular_basis(mean)
    tilts = np.column_stack((np.arctan2(a @ u, a @ mean), np.arctan2(a @ v, a @ mean)))  # radians
    centred = tilts - tilts.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    along = centred @ vt.T
    ranges = along.max(axis=0) - along.min(axis=0)
    return math.degrees(float(ranges.min()))


def pivot(
    rotations: ArrayLike,
    origins_mm: ArrayLike,
    *,
    min_readings: int = 20,
    min_spread_deg: float = 20.0,
) -> Pivot:
    """Tip ``h`` and seat ``c`` with ``R_i h + p_i = c`` for every reading, least squares.

    ``rotations`` (N, 3, 3) and ``origins_mm`` (N, 3) are the arm's last frame
    at each reading (base frame). Refuses fewer than ``min_readings`` or a
    swing whose narrower tilt range is under ``min_spread_deg``: the tip would
    then be poorly determined along the stylus's own swing axis.
    """
    r = np.asarray(rotations, dtype=np.float64)
    p = np.asarray(origins_mm, dtype=np.float64)
    if r.ndim != 3 or r.shape[1:] != (3, 3) or p.shape != (len(r), 3):
        raise GeometryError(f"rotations (N, 3, 3) and origins (N, 3), got {r.shape}, {p.shape}")
    if len(r) < min_readings:
        raise GeometryError(f"a pivot needs at least {min_readings} readings, got {len(r)}")
    spread = tilt_spread_deg(r[:, :, 2])
    if spread < min_spread_deg:
        raise GeometryError(
            f"the stylus tilted over {spread:.1f}° only; swing it at least {min_spread_deg:.0f}° "
            "in two directions about the seat"
        )
    n = len(r)
    a = np.concatenate((r, np.broadcast_to(-np.eye(3), (n, 3, 3))), axis=2).reshape(3 * n, 6)
    sol, *_ = np.linalg.lstsq(a, -p.reshape(-1), rcond=None)
    h, c = np.asarray(sol[:3], dtype=np.float64), np.asarray(sol[3:], dtype=np.float64)
    diff = np.einsum("nij,j->ni", r, h) + p - c
    cov = _sigma2(diff.reshape(-1), 6) * np.linalg.pinv(a.T @ a)
    return Pivot(h, c, np.linalg.norm(diff, axis=1), spread, np.sqrt(np.diag(cov)[:3]))
