"""Fits and frames with their uncertainties: hand-worked cases and a Monte Carlo of refits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from idcmm.calibration.features import fit_uncertainty, frame_uncertainty
from idcmm.calibration.geometry import fit_circle, fit_plane, fit_sphere, frame_3point
from idcmm.calibration.propagation import propagate, sensitivities
from idcmm.calibration.uncertainty import PointUncertainty


def sphere_points(n: int, radius: float, rng: np.random.Generator) -> np.ndarray:
    """Points over the upper half of a sphere about (10, 20, 30)."""
    v = rng.normal(size=(n, 3))
    v[:, 2] = np.abs(v[:, 2]) + 0.3
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return np.array([10.0, 20.0, 30.0]) + radius * v


def budget(
    points: np.ndarray,
    common: np.ndarray | None = None,
    joint_sd: float = 0.0,
    ball: np.ndarray | None = None,
) -> PointUncertainty:
    n = len(points)
    return PointUncertainty(
        points,
        np.broadcast_to([0.0, 0.0, -1.0], (n, 3)).copy(),
        np.zeros((n, 3, 0)) if common is None else common,
        np.zeros((n, 3, 1)) if ball is None else ball,
        np.broadcast_to(joint_sd**2 * np.eye(3), (n, 3, 3)).copy(),
    )


def by_name(quantities: list) -> dict:
    return {q.name: q for q in quantities}


def test_a_linear_result_propagates_exactly() -> None:
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(4, 3))
    common = rng.normal(size=(4, 3, 2)) * 0.01
    u = budget(pts, common, joint_sd=0.003)
    a = rng.normal(size=(2, 12))
    prop = propagate(lambda x: a @ x.ravel(), u)
    np.testing.assert_allclose(prop.value, a @ pts.ravel())
    np.testing.assert_allclose(prop.covariance, a @ u.joint_covariance() @ a.T, rtol=1e-7)
    _, s = sensitivities(lambda x: x.mean(axis=0), pts)
    np.testing.assert_allclose(s[:, 1, :], np.eye(3) / 4, atol=1e-9)


def test_a_common_scale_error_is_the_whole_diameter_error() -> None:
    """Each point moved radially by σ_s · (p − c): the diameter by 2Rσ_s, the centre not at all."""
    rng = np.random.default_rng(1)
    radius, sigma_s = 12.5, 2e-4
    pts = sphere_points(20, radius, rng)
    centre = np.array([10.0, 20.0, 30.0])
    scale = (sigma_s * (pts - centre))[:, :, None]
    shift = np.broadcast_to(np.diag([0.004, 0.0, 0.0])[None], (20, 3, 3))
    u = budget(pts, np.concatenate((scale, shift), axis=2))
    q = by_name(fit_uncertainty("sphere", fit_sphere(pts), u))
    assert q["diameter_mm"].parts["calibration"][0] == pytest.approx(2 * radius * sigma_s, rel=1e-4)
    np.testing.assert_allclose(q["centre_mm"].u, [0.004, 0.0, 0.0], atol=1e-8)
    assert q["diameter_mm"].to_json()["U"] == pytest.approx(4 * radius * sigma_s, rel=1e-4)


def test_sphere_uncertainty_agrees_with_refits_of_drawn_points() -> None:
    rng = np.random.default_rng(2)
    pts = sphere_points(20, 10.0, rng)
    common = rng.normal(size=(20, 3, 3)) * 0.002 + rng.normal(size=(1, 3, 3)) * 0.004
    u = budget(pts, common, joint_sd=0.003)
    q = by_name(fit_uncertainty("sphere", fit_sphere(pts), u))
    cov = u.joint_covariance()
    draws = rng.multivariate_normal(pts.ravel(), cov, size=1200)
    fits = [fit_sphere(d.reshape(20, 3)) for d in draws]
    diam = np.array([f.params["diameter_mm"] for f in fits])
    centres = np.array([f.params["centre_mm"] for f in fits])
    # a standard deviation from 1200 draws is within about 2 % (one sigma)
    assert diam.std() == pytest.approx(q["diameter_mm"].u[0], rel=0.08)
    np.testing.assert_allclose(centres.std(axis=0), q["centre_mm"].u, rtol=0.08)
    # the joints' part alone: the noise of 20 independent points, no form
    assert q["diameter_mm"].parts["joints"][0] < q["diameter_mm"].u[0]
    assert q["diameter_mm"].parts["form"][0] < 0.5 * q["diameter_mm"].parts["joints"][0]


def test_form_beyond_the_joints_noise_shows_as_form() -> None:
    rng = np.random.default_rng(3)
    pts = sphere_points(30, 10.0, rng)
    centre = np.array([10.0, 20.0, 30.0])
    lobed = centre + (pts - centre) * (1 + 0.002 * np.sign(np.sin(7 * pts[:, :1])))
    u = budget(lobed, joint_sd=0.001)
    fit = fit_sphere(lobed)
    q = by_name(fit_uncertainty("sphere", fit, u))
    form = q["diameter_mm"].parts["form"][0]
    assert form > 3 * q["diameter_mm"].parts["joints"][0]
    # the residual-only estimate of the fit sees the same scatter
    assert form == pytest.approx(
        math.sqrt(fit.uncertainty["diameter_mm"] ** 2 - q["diameter_mm"].parts["joints"][0] ** 2),
        rel=0.15,
    )


def test_a_calibration_bend_of_its_stated_size_is_not_counted_again_as_form() -> None:
    """Points bent by the calibration's own error: the residuals show it, the form adds nothing.

    The calibration's factor moves each point its own way (a different tip
    error at each stylus direction), so its error bends the sphere. Bent by
    0.9 of its expected residual size, the residuals hold no more than the
    budget explains: the form is 0, and the diameter's u is the calibration's
    and the joints' alone. The points' own wobble (``lobed``) still shows.
    """
    rng = np.random.default_rng(5)
    pts = sphere_points(20, 12.7, rng)
    common = rng.normal(size=(20, 3, 4)) * 0.01
    _, s = sensitivities(lambda x: fit_sphere(x).residuals_mm, pts)  # (N residuals, N, 3)
    shared = np.einsum("rni,nik->rk", s, common)
    expected = float(np.sum(shared**2)) + 0.0005**2 * float(np.sum(s**2))
    bend = np.einsum("nik,k->ni", common, np.ones(4))
    along = np.einsum("rni,ni->r", s, bend)
    bent = pts + bend * math.sqrt(0.9 * expected / float(along @ along))
    u = budget(bent, common, joint_sd=0.0005)
    fit = fit_sphere(bent)
    assert float(fit.residuals_mm @ fit.residuals_mm) > 5 * 0.0005**2 * 16  # far above the joints'
    q = by_name(fit_uncertainty("sphere", fit, u))["diameter_mm"]
    assert q.parts["form"][0] == 0.0
    assert q.parts["calibration"][0] > 3 * q.parts["joints"][0]
    lobed = bent + (bent - fit.params["centre_mm"]) * 0.01 * np.sign(np.sin(7 * bent[:, :1]))
    q2 = by_name(fit_uncertainty("sphere", fit_sphere(lobed), budget(lobed, common, 0.0005)))
    assert q2["diameter_mm"].parts["form"][0] > 0.5 * q2["diameter_mm"].parts["calibration"][0]


def test_plane_offset_and_tilt_by_hand() -> None:
    """A common shift along the normal moves the plane, a common turn tilts it."""
    g = np.linspace(-20, 20, 5)
    pts = np.array([[x, y, 0.0] for x in g for y in g])
    n = len(pts)
    shift = np.broadcast_to(np.array([0.0, 0.0, 0.002])[None, :, None], (n, 3, 1))
    turn = (1e-4 * np.cross([1.0, 0.0, 0.0], pts))[:, :, None]  # 1e-4 rad about x
    u = budget(pts, np.concatenate((shift, turn), axis=2))
    q = by_name(fit_uncertainty("plane", fit_plane(pts), u, axes=[[0.0, 0.0, -1.0]]))
    assert q["offset_mm"].u[0] == pytest.approx(0.002, rel=1e-6)
    assert q["tilt_deg"].u[0] == pytest.approx(math.degrees(1e-4), rel=1e-4)


def test_circle_reports_centre_diameter_and_tilt() -> None:
    t = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    pts = np.column_stack((5 * np.cos(t), 5 * np.sin(t), np.zeros_like(t)))
    u = budget(pts, joint_sd=0.002)
    q = by_name(fit_uncertainty("circle", fit_circle(pts), u))
    assert set(q) == {"centre_mm", "diameter_mm", "tilt_deg"}
    # radial noise σ over n points: the radius to σ/√n, the diameter twice that
    assert q["diameter_mm"].parts["joints"][0] == pytest.approx(2 * 0.002 / math.sqrt(12), rel=1e-3)


def test_frame_origin_and_axes_follow_a_common_shift_and_turn() -> None:
    o, x, xy = np.array([[0.0, 0, 0]]), np.array([[50.0, 0, 0]]), np.array([[0.0, 40, 0]])
    pts = np.vstack((o, x, xy))
    shift = np.broadcast_to(np.array([0.003, 0.0, 0.0])[None, :, None], (3, 3, 1))
    turn = (2e-4 * np.cross([0.0, 0.0, 1.0], pts))[:, :, None]  # about z, through the origin
    u = budget(pts, np.concatenate((shift, turn), axis=2))
    sets = [("origin", u.select([0])), ("x", u.select([1])), ("xy", u.select([2]))]
    frame, q = frame_uncertainty("3-point", sets)
    np.testing.assert_allclose(frame.matrix, frame_3point(o, x, xy).matrix)
    got = by_name(q)
    np.testing.assert_allclose(got["origin_mm"].u, [0.003, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(got["rotation_deg"].u, [0, 0, math.degrees(2e-4)], atol=1e-9)
