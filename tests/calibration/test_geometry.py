"""Frames, fits and the pivot against known shapes, known transforms and hand-worked cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from idcmm.calibration.geometry import (
    MIN_SEPARATION_MM,
    BallRadiusError,
    GeometryError,
    fit_circle,
    fit_cylinder,
    fit_line,
    fit_plane,
    fit_sphere,
    frame_3point,
    frame_321,
    orient,
    pivot,
    tilt_spread_deg,
)
from idcmm.calibration.presets import load_preset


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def rot_x(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


# ------------------------------------------------------------------------ frames
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_321_frame_from_points_on_known_planes_recovers_the_transform(seed):
    rng = np.random.default_rng(seed)
    q, t = random_rotation(rng), rng.uniform(-300, 300, 3)  # part -> base: x_b = q x_p + t

    def base(part):
        return np.asarray(part) @ q.T + t

    plane = np.column_stack((rng.uniform(10, 90, 8), rng.uniform(10, 90, 8), np.zeros(8)))
    # the stylus goes into the material: against the part's +Z, tilted a little
    axes = base(np.column_stack((rng.normal(0, 0.2, 8), rng.normal(0, 0.2, 8), -np.ones(8)))) - t
    xs = np.sort(rng.uniform(5, 95, 5))
    line = np.column_stack((xs, np.zeros(5), rng.uniform(3, 20, 5)))  # on the face y = 0
    origin = [[0.0, rng.uniform(5, 50), rng.uniform(3, 20)]]  # on the face x = 0
    frame = frame_321(base(plane), axes, base(line), base(origin))
    want = np.eye(4)
    want[:3, :3] = q.T
    want[:3, 3] = -q.T @ t
    np.testing.assert_allclose(frame.matrix, want, atol=1e-9)
    np.testing.assert_allclose(frame.origin_mm, t, atol=1e-9)
    np.testing.assert_allclose(frame.apply(base(plane))[:, 2], 0.0, atol=1e-9)


def test_321_frame_line_given_backwards_flips_x_and_y_not_z():
    plane = [[0, 0, 0], [50, 0, 0], [0, 50, 0], [40, 40, 0.0]]
    axes = [[0, 0, -1.0]] * 4
    line = [[90, 0, 5], [10, 0, 5.0]]  # taken from +x to -x
    frame = frame_321(plane, axes, line, [[100, 20, 5.0]])
    np.testing.assert_allclose(frame.rotation, np.diag([-1.0, -1.0, 1.0]), atol=1e-12)
    np.testing.assert_allclose(frame.origin_mm, [100, 0, 0], atol=1e-12)


def test_3point_frame_recovers_the_transform():
    rng = np.random.default_rng(9)
    q, t = random_rotation(rng), rng.uniform(-300, 300, 3)
    o, x, xy = t, q @ [70.0, 0, 0] + t, q @ [20.0, 45.0, 0] + t
    frame = frame_3point([o], [x], [xy])
    np.testing.assert_allclose(frame.rotation, q.T, atol=1e-12)
    np.testing.assert_allclose(frame.apply([xy]), [[20.0, 45.0, 0.0]], atol=1e-9)


def test_frames_refuse_degenerate_input():
    with pytest.raises(GeometryError, match="collinear"):
        fit_plane([[0, 0, 0], [1, 1, 1], [2, 2, 2.0]])
    with pytest.raises(GeometryError, match="X axis"):
        frame_3point([[0, 0, 0.0]], [[10, 0, 0.0]], [[20, 0, 0.0]])
    with pytest.raises(GeometryError, match="at least 3"):
        fit_plane([[0, 0, 0], [1, 0, 0.0]])


def test_frames_refuse_points_too_close_to_fix_a_direction():
    """Issue 19 item 4: an X point 0.001 mm from the origin gave a frame of noise."""
    o, xy = [[0, 0, 0.0]], [[0, 30, 0.0]]
    with pytest.raises(GeometryError, match=r"X point is 0\.001 mm from the origin; at least 5"):
        frame_3point(o, [[0.001, 0, 0]], xy)
    with pytest.raises(GeometryError, match=r"XY point is 2\.000 mm from the X axis"):
        frame_3point(o, [[30, 0, 0.0]], [[15, 2, 0.0]])
    just = MIN_SEPARATION_MM * 1.001  # at the stated separation: a frame
    frame_3point(o, [[just, 0, 0]], [[0, just, 0]])
    grid = np.array([[x, y, 0.0] for x in (0, 50, 100) for y in (0, 50, 100)])
    up = np.tile([0, 0, 1.0], (len(grid), 1))
    line = np.array([[0, -10, 5.0], [60, -10, 5.0]])
    frame_321(grid, up, line, [[-10, 20, 5.0]])
    with pytest.raises(GeometryError, match=r"plane's points span 2\.000 mm across it"):
        frame_321(grid * [1, 0.02, 1], up, line, [[-10, 20, 5.0]])
    with pytest.raises(GeometryError, match=r"line's points, seen on the plane span 0\.500"):
        frame_321(grid, up, [[0, -10, 5.0], [0.5, -10, 40.0]], [[-10, 20, 5.0]])


@pytest.mark.parametrize("fit", [fit_sphere, fit_circle, fit_cylinder])
def test_a_ball_larger_than_the_feature_is_refused_not_a_negative_radius(fit):
    """Issue 19 item 4: ``fit sphere --ball-radius 20`` on a 12.7 mm sphere said −7.3 mm."""
    rng = np.random.default_rng(5)
    t = rng.uniform(0, 2 * np.pi, 40)
    if fit is fit_sphere:
        pts = sphere_points(rng, 40, np.zeros(3), 12.7, 0.0)
    else:
        z = rng.uniform(0, 30, 40) if fit is fit_cylinder else np.zeros(40)
        pts = np.column_stack((12.7 * np.cos(t), 12.7 * np.sin(t), z))
    with pytest.raises(BallRadiusError, match="ball is larger than the feature"):
        fit(pts, 20.0)
    for bad in (math.nan, math.inf, -1.0):
        with pytest.raises(BallRadiusError, match="finite distance >= 0"):
            fit(pts, bad)
    assert fit(pts, 20.0, inside=True).params["radius_mm"] == pytest.approx(32.7, abs=1e-6)


# -------------------------------------------------------------------------- fits
def sphere_points(rng, n, centre, radius, noise):
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2])  # a reference sphere is probed from above only
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return centre + d * (radius + rng.normal(0, noise, (n, 1)))


def test_plane_fit_known_plane_and_normal_orientation():
    rng = np.random.default_rng(1)
    normal = np.array([1.0, 2.0, 2.0]) / 3.0
    u, v = np.array([2.0, -1.0, 0]) / math.sqrt(5), None
    v = np.cross(normal, u)
    pts = 10 + rng.uniform(-50, 50, (30, 1)) * u + rng.uniform(-50, 50, (30, 1)) * v
    exact = fit_plane(pts)
    assert abs(abs(exact.params["normal"] @ normal) - 1) < 1e-12
    assert exact.form_mm < 1e-9
    noisy = pts + rng.normal(0, 0.01, (30, 1)) * normal
    f = orient(fit_plane(noisy), [normal * -1] * 30)
    np.testing.assert_allclose(f.params["normal"], normal, atol=4 * math.radians(0.01))
    off = (f.params["point_mm"] - 10) @ normal
    assert abs(off) < 4 * f.uncertainty["offset_mm"]
    tilt = math.degrees(math.acos(min(1.0, f.params["normal"] @ normal)))
    assert tilt < 4 * f.uncertainty["tilt_deg"]
    assert f.n == 30 and 0.005 < f.rms_mm < 0.02


def test_line_fit_known_line():
    rng = np.random.default_rng(2)
    d = np.array([3.0, 4.0, 0.0]) / 5.0
    t = np.sort(rng.uniform(0, 100, 20))
    pts = np.array([1.0, 2.0, 3.0]) + np.outer(t, d)
    f = fit_line(pts)
    np.testing.assert_allclose(f.params["direction"], d, atol=1e-12)
    f2 = fit_line(pts[::-1])
    np.testing.assert_allclose(f2.params["direction"], -d, atol=1e-12)
    noisy = pts + rng.normal(0, 0.02, pts.shape)
    fn = fit_line(noisy)
    tilt = math.degrees(math.acos(min(1.0, fn.params["direction"] @ d)))
    assert tilt < 4 * fn.uncertainty["tilt_deg"]
    assert fn.form_mm == pytest.approx(2 * fn.residuals_mm.max())


def test_sphere_fit_known_sphere_with_ball_radius():
    rng = np.random.default_rng(3)
    centre, radius, ball = np.array([100.0, -50.0, 20.0]), 12.7, 1.5
    exact = fit_sphere(sphere_points(rng, 25, centre, radius + ball, 0.0), ball)
    np.testing.assert_allclose(exact.params["centre_mm"], centre, atol=1e-9)
    assert exact.params["diameter_mm"] == pytest.approx(2 * radius, abs=1e-9)
    assert exact.params["fitted_radius_mm"] == pytest.approx(radius + ball, abs=1e-9)
    f = fit_sphere(sphere_points(rng, 25, centre, radius + ball, 0.01), ball)
    err = f.params["centre_mm"] - centre
    assert np.all(np.abs(err) < 4 * f.uncertainty["centre_mm"])
    assert abs(f.params["radius_mm"] - radius) < 4 * f.uncertainty["radius_mm"]


def test_sphere_uncertainty_predicts_the_scatter_over_many_trials():
    # The predicted standard uncertainty of the radius must match the spread of the
    # radius over repeated noisy trials (an independent, empirical check of σ²(JᵀJ)⁻¹).
    rng = np.random.default_rng(4)
    centre, radius = np.array([0.0, 0.0, 0.0]), 10.0
    errors, predicted = [], []
    for _ in range(300):
        f = fit_sphere(sphere_points(rng, 20, centre, radius, 0.02))
        errors.append(f.params["radius_mm"] - radius)
        predicted.append(f.uncertainty["radius_mm"])
    assert np.std(errors) == pytest.approx(np.mean(predicted), rel=0.2)


def test_circle_fit_known_circle_tilted():
    rng = np.random.default_rng(5)
    r = rot_x(30) @ rot_y(-20)
    centre, radius = np.array([10.0, 20.0, 30.0]), 8.0
    ang = rng.uniform(0, 2 * math.pi, 16)
    local = np.column_stack((radius * np.cos(ang), radius * np.sin(ang), np.zeros(16)))
    pts = local @ r.T + centre
    f = fit_circle(pts)
    np.testing.assert_allclose(f.params["centre_mm"], centre, atol=1e-9)
    assert f.params["radius_mm"] == pytest.approx(radius, abs=1e-9)
    assert abs(abs(f.params["normal"] @ r[:, 2]) - 1) < 1e-12
    noisy = pts + rng.normal(0, 0.01, pts.shape)
    fb = fit_circle(noisy, 1.0, inside=True)  # a bore probed with a 1 mm ball
    assert abs(fb.params["fitted_radius_mm"] - radius) < 4 * fb.uncertainty["radius_mm"]
    assert fb.params["radius_mm"] == pytest.approx(fb.params["fitted_radius_mm"] + 1.0)


@pytest.mark.parametrize("length", [120.0, 6.0])  # a long shaft and a short wide bore
def test_cylinder_fit_known_cylinder(length):
    rng = np.random.default_rng(6)
    r = rot_x(50) @ rot_y(25)
    axis_point, radius = np.array([5.0, -5.0, 40.0]), 15.0
    n = 40
    ang, h = rng.uniform(0, 2 * math.pi, n), rng.uniform(0, length, n)
    local = np.column_stack((radius * np.cos(ang), radius * np.sin(ang), h))
    pts = local @ r.T + axis_point
    f = fit_cylinder(pts)
    assert abs(abs(f.params["direction"] @ r[:, 2]) - 1) < 1e-9
    assert f.params["radius_mm"] == pytest.approx(radius, abs=1e-8)
    off = f.params["point_mm"] - axis_point
    assert np.linalg.norm(off - (off @ r[:, 2]) * r[:, 2]) < 1e-8
    noisy = pts + rng.normal(0, 0.01, pts.shape)
    fn = fit_cylinder(noisy)
    assert abs(fn.params["radius_mm"] - radius) < 4 * fn.uncertainty["radius_mm"]
    assert fn.form_mm == pytest.approx(fn.residuals_mm.max() - fn.residuals_mm.min())


# ------------------------------------------------------------------------- pivot
def test_pivot_hand_worked_three_poses():
    # h = (1, 2, 3) in the stylus frame, seat c = (10, 20, 30). By hand, p = c - R h:
    #   R = I        : R h = (1, 2, 3)   -> p = (9, 18, 27)
    #   R = RotX(90) : R h = (1, -3, 2)  -> p = (9, 23, 28)
    #   R = RotY(90) : R h = (3, 2, -1)  -> p = (7, 18, 31)
    rotations = [np.eye(3), rot_x(90), rot_y(90)]
    origins = [[9, 18, 27], [9, 23, 28], [7, 18, 31.0]]
    result = pivot(rotations, origins, min_readings=3)
    np.testing.assert_allclose(result.tip_mm, [1, 2, 3], atol=1e-12)
    np.testing.assert_allclose(result.seat_mm, [10, 20, 30], atol=1e-12)
    assert result.max_mm < 1e-12 and result.spread_deg >= 89.999


def test_pivot_refuses_too_few_and_a_one_plane_swing():
    h, c = np.array([0.5, -1.0, 130.0]), np.array([200.0, 0.0, 50.0])
    rot = [rot_x(a) for a in np.linspace(-30, 30, 25)]  # swings about x only
    origins = [c - r @ h for r in rot]
    assert tilt_spread_deg([r[:, 2] for r in rot]) < 1e-6
    with pytest.raises(GeometryError, match="two directions"):
        pivot(rot, origins)
    with pytest.raises(GeometryError, match="at least 20"):
        pivot(rot[:5], origins[:5])


def test_pivot_noisy_cone_within_its_uncertainty():
    rng = np.random.default_rng(7)
    h, c = np.array([0.3, -0.2, 134.0]), np.array([250.0, 30.0, 20.0])
    rot = [rot_x(a) @ rot_y(b) for a, b in rng.uniform(-20, 20, (30, 2))]
    origins = np.array([c - r @ h for r in rot]) + rng.normal(0, 0.01, (30, 3))
    result = pivot(rot, origins)
    assert np.all(np.abs(result.tip_mm - h) < 4 * result.tip_uncertainty_mm)
    assert result.spread_deg >= 20.0 and 0.005 < result.rms_mm < 0.03


def test_stylus_frames_are_rotations_that_reproduce_any_tip():
    model = load_preset("paper-true")
    q = np.random.default_rng(8).uniform(-90, 90, (10, 5))
    rot, origin = model.stylus_frames(q)
    np.testing.assert_allclose(rot.transpose(0, 2, 1) @ rot, np.broadcast_to(np.eye(3), rot.shape),
                               atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    _, z = model.tip_and_axis(q)
    np.testing.assert_allclose(rot[:, :, 2], z, atol=1e-12)
    tip, _ = model.tip_and_axis(q)
    np.testing.assert_allclose(np.einsum("nij,j->ni", rot, model.tip_mm) + origin, tip, atol=1e-9)
