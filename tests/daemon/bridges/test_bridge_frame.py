"""The stylus frame shared by both bridges: z is the axis, x is carried continuously.

Checked against hand-worked cases and independent formulas (the rotation of a
quaternion, the bound on how far the minimal turn moves x), not against itself.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from idcmm.daemon.bridges.stylus_frame import StylusFrame, quaternion_xyzw


def _path(rng: np.random.Generator, n: int, step_rad: float) -> np.ndarray:
    """A random walk of unit axes, each step turning by about ``step_rad``."""
    z = np.array([0.0, 0.0, -1.0])
    out = []
    for _ in range(n):
        z = z + rng.normal(size=3) * step_rad
        z /= np.linalg.norm(z)
        out.append(z.copy())
    return np.array(out)


def _matrix_of_quaternion(q: tuple[float, float, float, float]) -> np.ndarray:
    """The textbook rotation of a unit quaternion (x, y, z, w)."""
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_stylus_pointing_down_from_the_base_axes_is_a_half_turn_about_x():
    r = np.array(StylusFrame().rotation((0.0, 0.0, -2.0)))  # length does not matter
    np.testing.assert_allclose(r, [[1, 0, 0], [0, -1, 0], [0, 0, -1]], atol=1e-15)
    np.testing.assert_allclose(quaternion_xyzw(tuple(map(tuple, r))), (1, 0, 0, 0), atol=1e-15)


def test_a_stylus_along_base_x_starts_from_base_y():
    r = np.array(StylusFrame().rotation((1.0, 0.0, 0.0)))
    np.testing.assert_allclose(r[:, 0], (0, 1, 0), atol=1e-15)
    np.testing.assert_allclose(r[:, 1], (0, 0, 1), atol=1e-15)  # z × x


def test_every_rotation_is_right_handed_orthonormal_with_z_on_the_axis():
    rng = np.random.default_rng(3)
    frame = StylusFrame()
    for z in _path(rng, 2000, 0.05):
        r = np.array(frame.rotation(tuple(z)))
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(r[:, 2], z, atol=1e-12)


def test_x_moves_no_more_than_the_axis_does():
    # the minimal turn: |Δx| ≤ |Δz| to first order (x ⊥ z, so |x·z'| ≤ |z' − z|)
    rng = np.random.default_rng(4)
    frame = StylusFrame()
    prev_x = prev_z = None
    for z in _path(rng, 3000, 0.02):
        x = np.array(frame.rotation(tuple(z)))[:, 0]
        if prev_x is not None:
            dz = np.linalg.norm(z - prev_z)
            assert np.linalg.norm(x - prev_x) <= dz * (1 + dz) + 1e-12
        prev_x, prev_z = x, z


def test_x_stays_put_while_the_axis_does_not_move_and_survives_a_reversal():
    frame = StylusFrame()
    first = frame.rotation((0.3, -0.2, -0.9))
    assert frame.rotation((0.3, -0.2, -0.9)) == first
    r = np.array(frame.rotation((-0.3, 0.2, 0.9)))  # 180°: projection fails, start again
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    with pytest.raises(ValueError, match="finite non-zero"):
        frame.rotation((0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="finite non-zero"):
        frame.rotation((math.nan, 0.0, 1.0))


def test_the_quaternion_gives_back_the_matrix_including_near_half_turns():
    rng = np.random.default_rng(5)
    frame = StylusFrame()
    axes = [*_path(rng, 500, 0.3), (1e-9, 1.0, 1e-9), (-1.0, 1e-9, 0.0), (0.0, 0.0, 1.0)]
    for z in axes:
        r = frame.rotation(tuple(z))
        q = quaternion_xyzw(r)
        assert math.isclose(sum(c * c for c in q), 1.0, abs_tol=1e-12) and q[3] >= 0.0
        np.testing.assert_allclose(_matrix_of_quaternion(q), r, atol=1e-12)
