"""The virtual arm: a true model whose sensors read a fixture's holes, with noise."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from idcmm.calibration.fixture import DOWN, Placement
from idcmm.calibration.ik import (
    IKMiss,
    readings_from_gamma,
    solve_branch,
    tangent_basis,
    wrap_clearance,
)
from idcmm.calibration.model import N_JOINTS, KinematicModel
from idcmm.calibration.planning.placements import (
    WRAP_MARGIN_DEG,
    _flip_plan,
)

#: Per-insertion joint-reading noise of the paper preset (degrees, Gaussian, every joint):
#: the true model's mean validation hole-distance error comes out ≈ 0.03 mm.
PAPER_NOISE_DEG = 0.004
#: What a session of a continuous (unquantised) simulated sensor records as its counts
#: per revolution: 2³², a resolution of 2·10⁻⁸° that no figure can see. A simulated arm
#: given ``counts_per_rev`` rounds its readings to them and records those instead.
CONTINUOUS_COUNTS_PER_REV: tuple[int, ...] = (1 << 32,) * N_JOINTS


class VirtualArm:
    """A true arm with noisy, optionally quantised sensors.

    ``noise_deg`` is the standard deviation of the Gaussian error of each
    joint reading of an insertion (seating of the stylus plus the sensor);
    ``counts_per_rev`` quantises readings to encoder counts as the arm would.
    """

    def __init__(
        self,
        true_model: KinematicModel,
        *,
        noise_deg: float = PAPER_NOISE_DEG,
        counts_per_rev: Sequence[int] | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        if not noise_deg >= 0:
            raise ValueError(f"`noise_deg` must be non-negative, got {noise_deg}")
        if counts_per_rev is not None:
            if len(counts_per_rev) != N_JOINTS or any(int(c) <= 0 for c in counts_per_rev):
                raise ValueError(f"`counts_per_rev` must be {N_JOINTS} positive integers")
            self.counts_per_rev: NDArray[np.float64] | None = np.array(counts_per_rev, float)
        else:
            self.counts_per_rev = None
        self.model = true_model
        self.noise_deg = float(noise_deg)
        self.rng = rng if rng is not None else np.random.default_rng()

    @property
    def recorded_counts_per_rev(self) -> tuple[int, ...]:
        """The counts per revolution a session of this arm records (its encoders, if any)."""
        if self.counts_per_rev is None:
            return CONTINUOUS_COUNTS_PER_REV
        return tuple(int(c) for c in self.counts_per_rev)

    def solve_ik(
        self,
        points_mm: ArrayLike,
        axes: ArrayLike,
        *,
        wrist_flipped: ArrayLike | bool = False,
        seed_gamma_deg: ArrayLike | None = None,
    ) -> NDArray[np.float64]:
        """True joint angles γ (N, 5), deg in [-180, 180), seating the tip at each point.

        The stylus lies along each axis (``axes`` (N, 3) or (3,)), the elbow up,
        the wrist as ``wrist_flipped`` asks. Raises ``ValueError`` naming the
        rows that did not converge or landed on another branch.
        """
        p = np.atleast_2d(np.asarray(points_mm, dtype=np.float64))
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"`points_mm` must have shape (N, 3) or (3,), got {p.shape}")
        a = np.broadcast_to(np.atleast_2d(np.asarray(axes, dtype=np.float64)), p.shape)
        norms = np.linalg.norm(a, axis=1)
        if not np.all(norms > 0):
            raise ValueError("every entry of `axes` must be a non-zero vector")
        fl = np.broadcast_to(np.asarray(wrist_flipped, dtype=bool), (p.shape[0],))
        gamma, ok, reasons = solve_branch(self.model, p, a / norms[:, None], fl, seed_gamma_deg)
        if not ok.all():
            bad = [f"row {i} ({reasons[i]})" for i in np.nonzero(~ok)[0][:10]]
            raise ValueError(
                f"unreachable with the stylus along the axis: {', '.join(bad)}"
                f"{' ...' if (~ok).sum() > 10 else ''}"
            )
        return gamma

    def readings(self, gamma_deg: ArrayLike, *, noise: bool = True) -> NDArray[np.float64]:
        """Sensor readings θ (N, 5) in [0, 360) for true joint angles γ (deg).

        The inverse of Eq. 11 (:func:`.ik.readings_from_gamma`), plus Gaussian
        noise of ``noise_deg`` if ``noise``, then rounded to whole encoder
        counts if the arm has ``counts_per_rev``.
        """
        theta = readings_from_gamma(self.model, gamma_deg)
        if noise and self.noise_deg > 0:
            theta = theta + self.rng.normal(0.0, self.noise_deg, theta.shape)
        if self.counts_per_rev is not None:
            step = 360.0 / self.counts_per_rev
            theta = np.round(theta / step) * step
        return np.mod(theta, 360.0)

    def insert(
        self, placements: Sequence[Placement], *, noise: bool = True
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Readings (q0, q1), each (M, 5), with the stylus in hole 0 and in hole 1 of each."""
        m = len(placements)
        if m == 0:
            return np.zeros((0, N_JOINTS)), np.zeros((0, N_JOINTS))
        holes = np.concatenate(
            (
                np.stack([p.holes_mm[0] for p in placements]),
                np.stack([p.holes_mm[1] for p in placements]),
            )
        )
        axes = np.concatenate([np.stack([p.axis for p in placements])] * 2)
        flips = np.array([p.wrist_flipped for p in placements] * 2)
        q = self.readings(self.solve_ik(holes, axes, wrist_flipped=flips), noise=noise)
        return q[:m], q[m:]

    def articulations(
        self,
        point_mm: ArrayLike,
        n: int,
        *,
        max_tilt_deg: float = 30.0,
        wrist_flip: bool | Literal["alternate"] = "alternate",
        noise: bool = True,
    ) -> NDArray[np.float64]:
        """Readings (n, 5) of ``n`` different poses with the tip at one point.

        The single-point articulation test: the tip rests in a conical seat
        and the operator swings the arm around it. The stylus axis takes ``n``
        directions spread over a cone of half-angle ``max_tilt_deg`` about the
        vertical (pointing down, golden-angle spiral), alternately with the
        wrist flipped if asked (where a direction has no pose in the asked
        posture it takes the other), so the poses differ in every joint.
        """
        if n < 1:
            raise ValueError(f"`n` must be at least 1, got {n}")
        if not 0 <= max_tilt_deg < 90:
            raise ValueError(f"`max_tilt_deg` must lie in [0, 90), got {max_tilt_deg}")
        p = np.asarray(point_mm, dtype=np.float64).reshape(3)
        k = np.arange(n)
        tilt = np.deg2rad(max_tilt_deg) * np.sqrt((k + 0.5) / n)
        turn = k * np.pi * (3.0 - np.sqrt(5.0))
        u, v = tangent_basis(DOWN[np.newaxis, :])
        points = np.broadcast_to(p, (n, 3))
        flips = _flip_plan(n, wrist_flip)
        gamma = np.zeros((n, N_JOINTS))
        todo = k
        for _ in range(8):
            c, s = np.cos(turn[todo])[:, None], np.sin(turn[todo])[:, None]
            axes = np.cos(tilt[todo])[:, None] * DOWN + np.sin(tilt[todo])[:, None] * (
                c * u + s * v
            )
            g, ok, reasons = solve_branch(self.model, points[todo], axes, flips[todo])
            # Tilted sideways, joint 4 sits near ±90° and the two wrist postures
            # are hard to tell apart: a converged pose in the other serves as well.
            ok |= np.array([r is IKMiss.OTHER_WRIST_BRANCH for r in reasons], dtype=bool)
            ok &= wrap_clearance(self.model, g) > WRAP_MARGIN_DEG
            gamma[todo[ok]] = g[ok]
            todo = todo[~ok]
            if todo.size == 0:
                return self.readings(gamma, noise=noise)
            turn[todo] += 0.3  # try a direction a little further round the cone
        raise ValueError(
            f"cannot articulate about {p.tolist()} mm within {max_tilt_deg}° of vertical "
            f"(poses {todo.tolist()[:10]} unreachable or at a reading's wrap)"
        )


def hole_distance_errors(
    model: KinematicModel, q0: ArrayLike, q1: ArrayLike, hole_distance_mm: float | None = None
) -> NDArray[np.float64]:
    """|D − |p⁰ − p¹|| (M,) in mm: how far the model's two hole positions miss D."""
    p0, _ = model.tip_and_axis(q0)
    p1, _ = model.tip_and_axis(q1)
    d = model.hole_distance_mm if hole_distance_mm is None else hole_distance_mm
    return np.abs(d - np.linalg.norm(p0 - p1, axis=1))
