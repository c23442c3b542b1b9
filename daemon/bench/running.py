"""The model a bench flow checks its readings against, refitted as the readings come in.

A wrong hole is mm off under any model, but a ball not fully seated (0.3 mm)
or lifted from the cone seat is not: the nominal model is itself off by up to
a millimetre on a pair and by several on a tilted stylus. So the flow keeps a
*running fit*: after every accepted reading a few Gauss–Newton steps adjust
the free parameters to the hole pairs' distances and the articulations' common
points recorded so far (the articulation places' points eliminated as the
mean of their tips), with a weak prior that holds the directions the data do
not see yet at the starting model. Its covariance says how well it predicts
the next reading: a check refuses only what lies outside the prediction by
a few standard deviations (:mod:`.checks`), so while the fit knows little
the check is lenient and it tightens as the fit converges.

The fit is a checker, not the calibration: it weights every pair and
articulation alike (a residual beyond :data:`HUBER` standard deviations
less, so that a slip not caught yet barely moves the prediction) and uses
the robust scale of its own residuals as their noise (with
:data:`DEFAULT_PAIR_MM` and :data:`DEFAULT_TIP_MM` until there are enough).
``calibrate`` frees every parameter but D, ``probe pivot`` the stylus tip
only, ``verify`` none (the calibration under test is the model).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from idcmm.calibration.model import INDEX_D, N_PARAMETERS, SLICE_TIP, KinematicModel
from idcmm.calibration.solver.cost import FixtureCost, kinematics
from idcmm.calibration.solver.identify import PARAMETER_SCALES
from idcmm.calibration.solver.noise import NoiseModel, robust_scale

#: Standard deviation of a pair's distance, mm, until the fit's residuals say (the emulated arm's).
DEFAULT_PAIR_MM = 0.07
#: Standard deviation of one articulation's tip per axis, mm, likewise.
DEFAULT_TIP_MM = 0.06
#: Prior standard deviation of each free parameter about the starting model (scaled units:
#: 1 mm, 1°, 0.01 of scale).
PRIOR_SCALED = 1.0
#: Residual degrees of freedom before the fit's own scale replaces the defaults.
MIN_DOF_FOR_SCALE = 8
#: Residuals beyond this many standard deviations are down-weighted (Huber).
HUBER = 2.0
#: Most Gauss–Newton steps per refit (the fit starts from the last one) …
STEPS = 3
#: … fewer once a step moves no parameter by more than this (scaled units: 1 µm, 0.001°).
CONVERGED = 1e-3

#: Every parameter but the fixture's D (``calibrate``).
ARM_PARAMETERS: tuple[int, ...] = tuple(i for i in range(N_PARAMETERS) if i != INDEX_D)
#: The stylus tip only (``probe pivot``: a new stylus on a calibrated arm).
TIP_PARAMETERS: tuple[int, ...] = tuple(range(SLICE_TIP.start, SLICE_TIP.stop))


@dataclass(frozen=True)
class Prediction:
    """What the running fit expects of one check: the deviation found and its standard
    deviation (per component), noise and the fit's own uncertainty together."""

    deviation: NDArray[np.float64]
    sd: NDArray[np.float64]

    def sigmas(self) -> float:
        """The largest deviation in standard deviations."""
        return float(np.max(np.abs(self.deviation) / self.sd))

    def size_mm(self) -> float:
        return float(np.linalg.norm(self.deviation))


class RunningFit:
    """See the module docstring. ``free`` are indices into the 29-vector."""

    def __init__(self, model: KinematicModel, free: Sequence[int] = ARM_PARAMETERS) -> None:
        self.start = model
        self.beta = tuple(model.beta_deg)
        self.x0 = model.to_vector()
        self.free = np.array(sorted(free), dtype=np.int64)
        self.scales = PARAMETER_SCALES[self.free]
        self.x = self.x0.copy()
        n = len(self.free)
        self.cov = np.eye(n) * PRIOR_SCALED**2
        self.pair_mm = DEFAULT_PAIR_MM
        self.tip_mm = DEFAULT_TIP_MM

    @property
    def model(self) -> KinematicModel:
        return KinematicModel.from_vector(self.x, beta_deg=self.beta)

    # ------------------------------------------------------------------ pieces
    def _kin(
        self, q: NDArray[np.float64], x: NDArray[np.float64] | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Tips (N, 3) and their derivatives by the free parameters in scaled units (N, 3, n)."""
        p, _, dp, _ = kinematics(self.x if x is None else x, q, self.beta)
        assert dp is not None
        return p, dp[:, :, self.free] * self.scales

    # --------------------------------------------------------------------- fit
    def refit(
        self,
        pairs: tuple[NDArray[np.float64], NDArray[np.float64]],
        places: Mapping[int, NDArray[np.float64]],
        d_mm: float,
    ) -> None:
        """Fit the free parameters to these pairs (q0, q1) and articulation places.

        Gauss–Newton steps from the last fit until one is below :data:`CONVERGED`
        (at most :data:`STEPS`): a reading of high leverage can move the fit far,
        and a single step from there leaves the other pairs' residuals off by
        several σ (a review would refuse a good reading).
        """
        q0, q1 = (np.asarray(a, dtype=np.float64).reshape(-1, 5) for a in pairs)
        blocks = [np.asarray(q, dtype=np.float64) for q in places.values() if len(q) >= 2]
        n = len(self.free)
        prior = np.eye(n) / PRIOR_SCALED**2
        for _ in range(STEPS if n else 0):
            r, j = _huber(*self._rows(q0, q1, blocks, d_mm)[:2])
            y = (self.x[self.free] - self.x0[self.free]) / self.scales
            step = np.linalg.solve(j.T @ j + prior, -(j.T @ r) - prior @ y)
            self.x[self.free] += step * self.scales
            if np.max(np.abs(step)) < CONVERGED:
                break
        r, j, pair_r, tip_r = self._rows(q0, q1, blocks, d_mm)
        self._scales(pair_r, tip_r, len(blocks))
        if n:
            _, jw = _huber(r, j)
            self.cov = np.asarray(np.linalg.inv(jw.T @ jw + prior), dtype=np.float64)

    def _rows(
        self,
        q0: NDArray[np.float64],
        q1: NDArray[np.float64],
        blocks: Sequence[NDArray[np.float64]],
        d_mm: float,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Whitened residuals and Jacobian of every pair and place (one pass of the kinematics),
        and the raw residuals of the pairs (mm) and of the places' tips (mm, per axis)."""
        m = q0.shape[0]
        sizes = [len(q) for q in blocks]
        p, dp = self._kin(np.vstack([q0, q1, *blocks]))
        n = dp.shape[2]
        diff = p[:m] - p[m : 2 * m]
        dist = np.linalg.norm(diff, axis=1)
        pair_r = dist - d_mm
        u = diff / np.where(dist > 0, dist, 1.0)[:, None]
        pair_j = np.einsum("mi,min->mn", u, dp[:m] - dp[m : 2 * m])
        tip_r, tip_j = [np.zeros(0)], [np.zeros((0, n))]
        at = 2 * m
        for k in sizes:
            pk, dk = p[at : at + k], dp[at : at + k]
            tip_r.append((pk - pk.mean(axis=0)).ravel())
            tip_j.append((dk - dk.mean(axis=0)).reshape(3 * k, n))
            at += k
        tr, tj = np.concatenate(tip_r), np.vstack(tip_j)
        r = np.concatenate((pair_r / self.pair_mm, tr / self.tip_mm))
        j = np.vstack((pair_j / self.pair_mm, tj / self.tip_mm))
        return r, j, pair_r, tr

    def _pair_rows(
        self, q0: NDArray[np.float64], q1: NDArray[np.float64], d_mm: float
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Distance errors |p0 − p1| − D (M,) and their derivatives (M, n)."""
        _, j, pair_r, _ = self._rows(q0, q1, [], d_mm)
        return pair_r, j * self.pair_mm

    def _scales(self, pair_r: NDArray[np.float64], tip_r: NDArray[np.float64], places: int) -> None:
        """The noise from the residuals' robust scale, once there are enough of them."""
        m, k = len(pair_r), len(tip_r) // 3
        rows = m + 3 * k
        dof = rows - len(self.free) - 3 * places
        if dof < MIN_DOF_FOR_SCALE:
            return
        inflate = float(np.sqrt(rows / dof))
        if m >= MIN_DOF_FOR_SCALE:
            center = float(np.median(pair_r)) if len(self.free) == 0 else 0.0
            self.pair_mm = max(DEFAULT_PAIR_MM / 2, robust_scale(pair_r, center=center) * inflate)
        if k >= MIN_DOF_FOR_SCALE:
            self.tip_mm = max(DEFAULT_TIP_MM / 2, robust_scale(tip_r, center=0.0) * inflate)

    # ---------------------------------------------------------------- predict
    def pair(
        self,
        q0: Sequence[float],
        q1: Sequence[float],
        d_mm: float,
        noise_mm: float | None = None,
    ) -> Prediction:
        """A pair's distance off D, against the fit (noise and the fit's uncertainty).

        ``noise_mm``, the pair's distance noise by the physical noise model
        (:func:`pair_noise_mm`), is the least its noise is taken to be, as in
        :meth:`stand_out_pairs`."""
        a = np.array([q0], dtype=np.float64)
        b = np.array([q1], dtype=np.float64)
        e, j = self._pair_rows(a, b, d_mm)
        sd = self.pair_mm if noise_mm is None else max(self.pair_mm, float(noise_mm))
        var = sd**2 + float(j[0] @ self.cov @ j[0])
        return Prediction(e, np.array([np.sqrt(var)]))

    def tip_off(self, q: Sequence[float], others: NDArray[np.float64]) -> Prediction:
        """An articulation's tip from the mean of the ``others`` at its place (per axis)."""
        p, dp = self._kin(np.vstack((np.asarray(q, dtype=np.float64), others)))
        dev = p[0] - p[1:].mean(axis=0)
        g = dp[0] - dp[1:].mean(axis=0)
        var = self.tip_mm**2 * (1.0 + 1.0 / len(others)) + np.einsum("in,nm,im->i", g, self.cov, g)
        return Prediction(dev, np.sqrt(var))

    def place_deviations(self, q: NDArray[np.float64]) -> list[Prediction]:
        """Each of a place's articulations (k ≥ 2) against the mean of the others."""
        p, dp = self._kin(np.asarray(q, dtype=np.float64))
        k = len(p)
        others_p = (p.sum(axis=0) - p) / (k - 1)
        g = dp - (dp.sum(axis=0) - dp) / (k - 1)
        var = self.tip_mm**2 * (1.0 + 1.0 / (k - 1)) + np.einsum("kin,nm,kim->ki", g, self.cov, g)
        return [Prediction(p[i] - others_p[i], np.sqrt(var[i])) for i in range(k)]

    def predicted_pair_mm(
        self, pairs: tuple[NDArray[np.float64], NDArray[np.float64]], d_mm: float
    ) -> tuple[float, float]:
        """The RMS distance error of a held-out pair at these pairs' poses, as the fit predicts
        it (the noise and the fit's own uncertainty there), and the noise alone (mm)."""
        q0, q1 = pairs
        _, j = self._pair_rows(q0, q1, d_mm)
        fit_var = float(np.mean(np.einsum("mn,nk,mk->m", j, self.cov, j))) if len(j) else 0.0
        return float(np.sqrt(self.pair_mm**2 + fit_var)), self.pair_mm

    def predicted_spread_mm(self, places: Sequence[NDArray[np.float64]]) -> tuple[float, float]:
        """The RMS distance of an articulation's tip from its place's mean at these places'
        poses, as the fit predicts it (noise and uncertainty), and the noise alone (mm)."""
        total = floor = 0.0
        count = 0
        for q in places:
            k = len(q)
            if k < 2:
                continue
            _, dp = self._kin(np.asarray(q, dtype=np.float64))
            g = dp - dp.mean(axis=0)
            noise = 3.0 * self.tip_mm**2 * (k - 1)
            total += noise + float(np.einsum("kin,nm,kim->", g, self.cov, g))
            floor += noise
            count += k
        if count == 0:
            return float("inf"), 0.0
        return float(np.sqrt(total / count)), float(np.sqrt(floor / count))

    def tips(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        p, _, _, _ = kinematics(
            self.x, np.asarray(q, dtype=np.float64), self.beta, derivatives=False
        )
        return p

    def stand_out_pairs(
        self,
        pairs: tuple[NDArray[np.float64], NDArray[np.float64]],
        d_mm: float,
        noise_mm: NDArray[np.float64] | None = None,
    ) -> tuple[int, float, float] | None:
        """The pair (its index) the fit holding it explains worst: its deleted residual in
        standard deviations and in mm. ``None`` while the fit is not over-determined.

        ``noise_mm`` (M,), each pair's distance noise by the physical noise model
        (:func:`pair_noise_mm`), is the least its standard deviation is taken to be: the
        residuals' robust scale of some twenty pairs can come out at half the noise, and
        a pair 2 σ off would then stand out at 4."""
        q0, q1 = pairs
        e, j = self._pair_rows(q0, q1, d_mm)
        jw = j / self.pair_mm
        h = np.einsum("mn,nk,mk->m", jw, self.cov, jw)
        keep = h < 0.95  # a pair the fit hangs on alone cannot be judged by the others
        if not np.any(keep):
            return None
        sd = self.pair_mm if noise_mm is None else np.maximum(self.pair_mm, noise_mm)
        deleted = np.where(keep, e / np.maximum(1.0 - h, 0.05), 0.0)
        sig = np.where(keep, np.abs(e) / (sd * np.sqrt(np.maximum(1.0 - h, 0.05))), 0.0)
        k = int(np.argmax(sig))
        return k, float(sig[k]), float(abs(deleted[k]))


def pair_noise_mm(
    fit: RunningFit, q0: NDArray[np.float64], q1: NDArray[np.float64], noise: NoiseModel
) -> NDArray[np.float64]:
    """Each pair's distance standard deviation (mm) by ``noise`` under the fit's model: each
    joint's reading variance of both holes through the distance, and the two seatings (the
    solve's own weighting, :meth:`~idcmm.calibration.solver.noise.NoiseModel.hole_covariance`)."""
    holes = FixtureCost.build(q0, q1, beta_deg=fit.beta)
    var = noise.hole_covariance(holes.reading_jacobian(fit.x))[:, 0, 0]
    return np.asarray(np.sqrt(var), dtype=np.float64)


def _huber(
    r: NDArray[np.float64], j: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Whitened rows down-weighted beyond :data:`HUBER` standard deviations (Huber's weights),
    so that one slip the checks have not caught yet moves the prediction little."""
    w = np.sqrt(np.minimum(1.0, HUBER / np.maximum(np.abs(r), 1e-12)))
    return r * w, j * w[:, None]
