"""The stylus as a rigid frame for trackers: z along the stylus axis, x carried along.

A five-axis arm measures the tip and the stylus axis, not a roll about that axis,
so the frame's x axis is a convention. Any rule that makes x a function of the
axis alone must jump somewhere (a continuous tangent field on the sphere has a
zero), so x is *transported* instead: each new axis keeps the previous x with the
smallest turn, by projecting it onto the plane normal to the new z. The result is
continuous however the stylus turns; it depends on the path (after a closed tour
of the axis x may come back turned about z), which is harmless for a symmetric
stylus and is documented for the users of the rotation (docs/bridges.md).

The first x is the base frame's x axis projected onto that plane (the base y
axis when the stylus lies within 25° of base x); the same start is used again if
the axis ever turns by nearly 180° between two updates, where projection fails.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

Vec3 = tuple[float, float, float]
Matrix3 = tuple[Vec3, Vec3, Vec3]

#: |z · base x| above which the start uses base y (cos 25°).
_SEED_LIMIT = 0.9
#: Shortest projected x that still defines a direction.
_MIN_NORM = 1e-6


def _unit(v: Sequence[float]) -> Vec3:
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if not n > 0.0 or not math.isfinite(n):
        raise ValueError(f"the stylus axis must be a finite non-zero vector, got {tuple(v)}")
    return (v[0] / n, v[1] / n, v[2] / n)


def _reject(x: Vec3, z: Vec3) -> tuple[Vec3, float]:
    """``x`` minus its component along unit ``z``, and the remainder's length."""
    d = x[0] * z[0] + x[1] * z[1] + x[2] * z[2]
    r = (x[0] - d * z[0], x[1] - d * z[1], x[2] - d * z[2])
    return r, math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])


def _cross(a: Vec3, b: Vec3) -> Vec3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


class StylusFrame:
    """Rotation matrices whose z column is the stylus axis, with x transported between calls."""

    __slots__ = ("_x",)

    def __init__(self) -> None:
        self._x: Vec3 | None = None

    def reset(self) -> None:
        """Forget the carried x: the next rotation starts from the base axes again."""
        self._x = None

    def rotation(self, axis: Sequence[float]) -> Matrix3:
        """Rows of the rotation (columns x, y, z in the base frame) for the stylus ``axis``."""
        z = _unit(axis)
        x, n = (0.0, 0.0, 0.0), 0.0
        if self._x is not None:
            x, n = _reject(self._x, z)
        if n < _MIN_NORM:
            seed = (0.0, 1.0, 0.0) if abs(z[0]) > _SEED_LIMIT else (1.0, 0.0, 0.0)
            x, n = _reject(seed, z)
        x = (x[0] / n, x[1] / n, x[2] / n)
        y = _cross(z, x)
        self._x = x
        return ((x[0], y[0], z[0]), (x[1], y[1], z[1]), (x[2], y[2], z[2]))


def quaternion_xyzw(r: Matrix3) -> tuple[float, float, float, float]:
    """The unit quaternion (x, y, z, w; ROS order, w ≥ 0) of a rotation matrix given by rows.

    Shepperd's method: divide by the largest of the four diagonal combinations so
    that no branch loses precision near 180° turns.
    """
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = r
    trace = m00 + m11 + m22
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = ((m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s)
    elif m00 >= m11 and m00 >= m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = (0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s)
    elif m11 >= m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s)
    if q[3] < 0.0:
        q = (-q[0], -q[1], -q[2], -q[3])
    n = math.sqrt(sum(c * c for c in q))
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
