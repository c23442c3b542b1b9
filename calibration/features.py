"""Fitted features and part frames with their standard uncertainties, parted by cause.

A fit of :mod:`.geometry` is a function of the measured points, so its
quantities (a sphere's centre and diameter, a plane's position and tilt, a
frame's origin and axes) take the points' uncertainty through it
(:mod:`.propagation`), each part kept apart:

* ``calibration``: correlated across the points, so a fit does not average
  it away; it dominates a sphere's diameter, which an RMS of residuals never
  shows;
* ``ball``: the stylus ball's radius, common to every point;
* ``joints``: each point's own reading noise, which a fit of many points does
  average;
* ``form``: the residuals' scatter beyond what the budget explains (the
  part's own form, a point not quite on it): one variance ``σ_f²`` along each
  point's normal, propagated like the joints' part, from the residuals by
  their expectation ``E[rᵀr] = tr(M C Mᵀ)`` (``M`` the residuals' derivatives
  by the points, ``C`` the points' covariance): ``σ_f²`` is what ``rᵀr``
  leaves beyond the joints', the ball's and the calibration's shares, divided
  by ``tr(M P Mᵀ)`` (``P`` the normals' projectors), never below 0. The
  calibration's share is the part of its error that bends the feature (a
  different tip error at each stylus direction over a sphere): it is in the
  residuals and already in the ``calibration`` part, so it is not counted again.

The expanded uncertainty is ``U = k·u`` with ``k = 2`` (about 95 % for a
normal distribution). Directions report a tilt: the standard deviation of
the angle in its most uncertain direction, degrees.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from idcmm.calibration.geometry import (
    Fit,
    Frame,
    fit_circle,
    fit_cylinder,
    fit_line,
    fit_plane,
    fit_sphere,
    frame_3point,
    frame_321,
    offset_plane,
    orient,
)
from idcmm.calibration.propagation import Propagated, propagate_sensitivities, sensitivities
from idcmm.calibration.uncertainty import PointUncertainty

Array = NDArray[np.float64]

#: The coverage factor of every expanded uncertainty reported.
K_COVERAGE = 2.0
PARTS = ("calibration", "ball", "joints", "form")


@dataclass(frozen=True)
class Quantity:
    """One reported quantity's standard uncertainty, whole and by part (same shape: 1 or 3)."""

    name: str
    u: tuple[float, ...]
    parts: dict[str, tuple[float, ...]]

    def to_json(self) -> dict[str, Any]:
        def one(v: tuple[float, ...]) -> float | list[float]:
            return v[0] if len(v) == 1 else list(v)

        return {
            "u": one(self.u),
            "U": one(tuple(K_COVERAGE * v for v in self.u)),
            "k": K_COVERAGE,
            **{part: one(v) for part, v in self.parts.items()},
        }


# ---------------------------------------------------------------- reductions
#: How a block of a result's covariance is read: per axis (a centre, an origin,
#: a scalar), its largest direction (an axis's offset across itself, mm) or a
#: unit vector's tilt in its largest direction (degrees).
Reduce = Callable[[Array], tuple[float, ...]]


def per_axis(cov: Array) -> tuple[float, ...]:
    return tuple(float(math.sqrt(max(v, 0.0))) for v in np.diag(cov))


def largest(cov: Array) -> tuple[float, ...]:
    return (math.sqrt(max(float(np.linalg.eigvalsh(0.5 * (cov + cov.T))[-1]), 0.0)),)


def tilt_deg(cov: Array) -> tuple[float, ...]:
    return (math.degrees(largest(cov)[0]),)


Layout = list[tuple[str, slice, Reduce]]


def quantities(prop: Propagated, layout: Layout, form: Array | None = None) -> list[Quantity]:
    """The reported quantities of a propagated result, by its ``layout``."""
    covs = {"calibration": prop.calibration, "ball": prop.ball, "joints": prop.joints}
    if form is not None:
        covs["form"] = form
    total = sum(covs.values(), np.zeros_like(prop.calibration))
    out = []
    for name, sl, reduce in layout:
        parts = {p: reduce(c[sl, sl]) for p, c in covs.items()}
        out.append(Quantity(name, reduce(total[sl, sl]), parts))
    return out


# ---------------------------------------------------------------------- fits
def _aligned(v: Array, ref: Array) -> Array:
    return v if float(v @ ref) >= 0.0 else -v


def residual_vector(fit: Fit, points_mm: Array) -> Array:
    """The residuals a fit leaves, as a vector: a surface's signed distances (N,),
    a line's offsets across it (3N,: two directions per point)."""
    if fit.kind != "line":
        return fit.residuals_mm
    d = fit.params["direction"]
    v = points_mm - fit.params["point_mm"]
    return (v - np.outer(v @ d, d)).ravel()


def _fit_function(
    kind: str, base: Fit, *, ball_radius_mm: float, inside: bool, axes: Array | None
) -> tuple[Callable[[Array], Array], Layout]:
    """The fit as a function of the points, and how to read its result.

    The function returns the layout's values followed by the fit's
    :func:`residual_vector`.
    """
    c0 = base.params.get("point_mm", base.params.get("centre_mm"))
    if kind == "sphere":

        def sphere(x: Array) -> Array:
            f = fit_sphere(x, ball_radius_mm, inside=inside)
            return np.array([*f.params["centre_mm"], f.params["diameter_mm"], *f.residuals_mm])

        return sphere, [
            ("centre_mm", slice(0, 3), per_axis),
            ("diameter_mm", slice(3, 4), per_axis),
        ]
    if kind == "circle":
        n0 = base.params["normal"]

        def circle(x: Array) -> Array:
            f = fit_circle(x, ball_radius_mm, inside=inside)
            n = _aligned(f.params["normal"], n0)
            return np.array([*f.params["centre_mm"], f.params["diameter_mm"], *n, *f.residuals_mm])

        return circle, [
            ("centre_mm", slice(0, 3), per_axis),
            ("diameter_mm", slice(3, 4), per_axis),
            ("tilt_deg", slice(4, 7), tilt_deg),
        ]
    if kind in ("line", "cylinder"):
        d0 = base.params["direction"]

        def linear(x: Array) -> Array:
            f = fit_line(x) if kind == "line" else fit_cylinder(x, ball_radius_mm, inside=inside)
            d = _aligned(f.params["direction"], d0)
            v = f.params["point_mm"] - c0
            across = v - (v @ d) * d
            size = [f.params["diameter_mm"]] if kind == "cylinder" else []
            return np.array([*across, *d, *size, *residual_vector(f, x)])

        name = "offset_mm" if kind == "line" else "point_mm"
        layout: Layout = [(name, slice(0, 3), largest), ("tilt_deg", slice(3, 6), tilt_deg)]
        if kind == "cylinder":
            layout.append(("diameter_mm", slice(6, 7), per_axis))
        return linear, layout
    n0 = base.params["normal"]

    def plane(x: Array) -> Array:
        f = fit_plane(x)
        r = f.residuals_mm
        if axes is not None:
            f = orient(f, axes)
        if ball_radius_mm:
            f = offset_plane(f, -ball_radius_mm)
        n = _aligned(f.params["normal"], n0)
        return np.array([float(n @ (f.params["point_mm"] - c0)), *n, *r])

    return plane, [("offset_mm", slice(0, 1), per_axis), ("tilt_deg", slice(1, 4), tilt_deg)]


def residual_directions(fit: Fit, points_mm: Array) -> Array:
    """Projectors (N, 3, 3) onto the directions each point's residual measures.

    A surface's residual is along its normal (``n nᵀ``); a line's is the
    whole offset across it (``I − d dᵀ``, two directions).
    """
    p = fit.params
    if fit.kind == "line":
        d = p["direction"]
        return np.broadcast_to(np.eye(3) - np.outer(d, d), (len(points_mm), 3, 3)).copy()
    if fit.kind == "plane":
        v = np.broadcast_to(p["normal"], points_mm.shape)
    elif fit.kind == "sphere":
        v = points_mm - p["centre_mm"]
    elif fit.kind == "circle":
        v = points_mm - p["centre_mm"]
        v = v - np.outer(v @ p["normal"], p["normal"])
    else:  # a cylinder: away from its axis
        v = points_mm - p["point_mm"]
        v = v - np.outer(v @ p["direction"], p["direction"])
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    n = np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)
    return np.einsum("ni,nj->nij", n, n)


def fit_uncertainty(
    kind: str,
    fit: Fit,
    points: PointUncertainty,
    *,
    ball_radius_mm: float = 0.0,
    inside: bool = False,
    axes: ArrayLike | None = None,
) -> list[Quantity]:
    """The standard uncertainty of each of ``fit``'s reported quantities, by part.

    ``fit`` is the fit of ``points.points_mm`` made as ``idcmmd fit`` makes it
    (``ball_radius_mm``, ``inside``, and ``axes`` for a plane's side).
    """
    ax = None if axes is None else np.asarray(axes, dtype=np.float64)
    fn, layout = _fit_function(kind, fit, ball_radius_mm=ball_radius_mm, inside=inside, axes=ax)
    values, sens = sensitivities(fn, points.points_mm)
    nq = max(sl.stop for _, sl, _ in layout)
    s, m = sens[:nq], sens[nq:]  # the quantities' and the residuals' derivatives
    prop = propagate_sensitivities(values[:nq], s, points)
    proj = residual_directions(fit, points.points_mm)
    observed = float(values[nq:] @ values[nq:])
    shared = np.einsum("rni,nik->rk", m, points.common_factor)
    explained = float(np.einsum("rni,nij,rnj->", m, points.joints, m)) + float(np.sum(shared**2))
    unit = float(np.einsum("rni,nij,rnj->", m, proj, m))
    excess = max(observed - explained, 0.0) / unit if unit > 1e-12 * len(m) else 0.0
    form = excess * np.einsum("qni,nij,pnj->qp", s, proj, s)
    return quantities(prop, layout, form)


# -------------------------------------------------------------------- frames
FRAME_LAYOUT: Layout = [
    ("origin_mm", slice(0, 3), per_axis),
    ("rotation_deg", slice(3, 6), per_axis),
]


def _frame_result(frame: Frame, base: Frame) -> Array:
    """The origin's shift and the axes' small rotation from ``base``, in ``base``'s part axes."""
    r0 = base.rotation
    shift = r0 @ (frame.origin_mm - base.origin_mm)
    e = frame.rotation @ r0.T  # the part axes turned: I + [ω]× for a small turn
    w = 0.5 * (e - e.T)
    return np.array([*shift, *np.degrees([w[2, 1], w[0, 2], w[1, 0]])])


def frame_uncertainty(
    method: str, sets: Sequence[tuple[str, PointUncertainty]], axes: ArrayLike | None = None
) -> tuple[Frame, list[Quantity]]:
    """A frame from its named point sets (in the method's order) and its uncertainty.

    ``method`` is ``3-2-1`` (sets plane, line, origin; ``axes`` the plane
    points' stylus directions) or ``3-point`` (origin, x, xy). The origin's
    uncertainty is along the part's X, Y, Z; ``rotation_deg`` is the axes'
    turn about each part axis.
    """
    sizes = [u.n for _, u in sets]
    bounds = np.cumsum([0, *sizes])
    together = PointUncertainty.concatenate([u for _, u in sets])

    def make(x: Array) -> Frame:
        parts = [x[a:b] for a, b in itertools.pairwise(bounds)]
        if method == "3-2-1":
            if axes is None:
                raise ValueError("a 3-2-1 frame needs the plane points' stylus directions")
            return frame_321(parts[0], axes, parts[1], parts[2])
        return frame_3point(parts[0], parts[1], parts[2])

    base = make(together.points_mm)
    value, s = sensitivities(lambda x: _frame_result(make(x), base), together.points_mm)
    return base, quantities(propagate_sensitivities(value, s, together), FRAME_LAYOUT)
