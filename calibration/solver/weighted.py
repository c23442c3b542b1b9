"""The calibration's least squares: hole pairs and articulations, each weighted by its noise.

Errors in variables: what is measured are joint readings, and their noise
reaches each residual through that reading's own Jacobian. A hole pair's five
terms (:mod:`.cost`) have the covariance ``G Σ Gᵀ`` with ``G`` their
derivatives by the pair's ten readings and ``Σ = diag(σ_j²)`` the joint
noise, plus the balls' seating on the distance; an articulation's tip
(:mod:`.articulation`) has ``P Σ Pᵀ``, ``P`` its derivatives by its five
readings, plus the cone's seating. Both come from one physical model
(:class:`.noise.NoiseModel`). Each residual is multiplied by the inverse
square root ``W`` of its covariance, so that the whole vector is white noise
at the true arm: a location where the arm amplifies noise (stretched out, the
wrist near a singularity) counts less, a well-conditioned one more, and hole
pairs and articulations compare on one scale without hand-set weights. The
directions the noise does not reach (a hole pair's cross product along the
stylus and its second-order dot term) get a zero row: they carry no
information beyond what the others say.

``W`` is taken once, at the nominal model: it hardly changes over the size of
a calibration, and one fixed objective lets every stage of a solve be judged
by the same number (:meth:`Problem.cost`).

Unknowns are the free arm parameters in scaled units
``y = (x − x_nominal) / PARAMETER_SCALES`` and the point ``c_k`` of each
articulation place (mm). A weak prior adds ``prior_weight · y``: the fixture
sees some directions only faintly (joints 2 and 3 nearly parallel) and the
prior keeps those at the nominal instead of amplifying noise into them.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from idcmm.calibration.model import INDEX_D
from idcmm.calibration.solver.articulation import ArticulationCost
from idcmm.calibration.solver.cost import N_TERMS, FixtureCost, kinematics_many, terms_many
from idcmm.calibration.solver.identify import PARAMETER_SCALES
from idcmm.calibration.solver.noise import NoiseModel

#: Relative eigenvalue of a residual covariance below which the noise does not reach.
_REACH = 1e-8


def inverse_sqrt(cov: NDArray[np.float64]) -> NDArray[np.float64]:
    """W (N, k, k) with W C Wᵀ = I on the directions each C (N, k, k) reaches, 0 elsewhere."""
    w, v = np.linalg.eigh(cov)
    keep = w > w[:, -1:] * _REACH
    inv = np.where(keep, 1.0 / np.sqrt(np.where(keep, w, 1.0)), 0.0)
    return np.transpose(v, (0, 2, 1)) * inv[:, :, None]


@dataclass
class Problem:
    """One weighted least-squares problem over the free unknowns and the place points."""

    holes: FixtureCost
    arts: ArticulationCost | None
    x_nominal: NDArray[np.float64]
    #: The 29-vector that held unknowns keep (free ones are overwritten).
    x_base: NDArray[np.float64]
    free: NDArray[np.int64]
    noise: NoiseModel
    prior_weight: float
    w_holes: NDArray[np.float64]
    w_arts: NDArray[np.float64]

    @classmethod
    def build(
        cls,
        holes: FixtureCost,
        arts: ArticulationCost | None,
        x_nominal: NDArray[np.float64],
        x_base: NDArray[np.float64],
        free: Sequence[int] | NDArray[np.int64],
        noise: NoiseModel,
        *,
        prior_weight: float = 1.0,
        weights_at: NDArray[np.float64] | None = None,
    ) -> Problem:
        """Weights from ``noise`` propagated at ``weights_at`` (default: the nominal)."""
        if not np.all(noise.joint_sd_deg() > 0):
            raise ValueError(f"`noise`: every joint needs a positive noise, got {noise}")
        at = x_nominal if weights_at is None else weights_at
        unit = holes.with_weights(np.ones(N_TERMS))
        w_holes = inverse_sqrt(noise.hole_covariance(unit.reading_jacobian(at)))
        if arts is not None and arts.n_readings:
            w_arts = inverse_sqrt(noise.tip_covariance(arts.reading_jacobian(at)))
        else:
            arts, w_arts = None, np.zeros((0, 3, 3))
        return cls(
            unit,
            arts,
            np.asarray(x_nominal, dtype=np.float64),
            np.asarray(x_base, dtype=np.float64),
            np.asarray(free, dtype=np.int64),
            noise,
            float(prior_weight),
            w_holes,
            w_arts,
        )

    def with_noise(self, noise: NoiseModel, *, weights_at: NDArray[np.float64]) -> Problem:
        """The same data and unknowns weighted by another noise model."""
        return Problem.build(
            self.holes,
            self.arts,
            self.x_nominal,
            self.x_base,
            self.free,
            noise,
            prior_weight=self.prior_weight,
            weights_at=weights_at,
        )

    # ------------------------------------------------------------------ unknowns
    @property
    def scales(self) -> NDArray[np.float64]:
        return PARAMETER_SCALES[self.free]

    @property
    def n_free(self) -> int:
        return int(self.free.size)

    @property
    def n_centres(self) -> int:
        return 3 * self.arts.n_places if self.arts is not None else 0

    def x_of(self, y: NDArray[np.float64]) -> NDArray[np.float64]:
        x = self.x_base.copy()
        x[self.free] = self.x_nominal[self.free] + y * self.scales
        return x

    def xs_of(self, ys: NDArray[np.float64]) -> NDArray[np.float64]:
        xs = np.repeat(self.x_base[None, :], ys.shape[0], axis=0)
        xs[:, self.free] = self.x_nominal[self.free] + ys * self.scales
        return xs

    def y_of(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        return (x[self.free] - self.x_nominal[self.free]) / self.scales

    @property
    def data_rows(self) -> int:
        """Residuals that carry information: hole rows the noise reaches, 3 per articulation."""
        rows = int(np.count_nonzero(np.any(self.w_holes != 0.0, axis=2)))
        return rows + (3 * self.arts.n_readings if self.arts is not None else 0)

    @property
    def dof(self) -> int:
        """Degrees of freedom of the data χ²: rows minus every estimated unknown (points too)."""
        return max(self.data_rows - self.n_free - self.n_centres, 1)

    # --------------------------------------------------------------- evaluation
    def _info(self) -> NDArray[np.float64]:
        return np.transpose(self.w_arts, (0, 2, 1)) @ self.w_arts

    def centres(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """The best point of each place for ``x`` (K, 3), weighted as the residuals are."""
        if self.arts is None:
            return np.zeros((0, 3))
        return self.arts.centres(self.arts.points(x), self._info())

    def split(self, x: NDArray[np.float64]) -> tuple[float, float, float]:
        """(hole χ², articulation χ², prior) at ``x``, the points at their best."""
        t = self.holes.terms(x)
        rh = np.einsum("mij,mj->mi", self.w_holes, t)
        ra = 0.0
        if self.arts is not None:
            r = self.arts.residuals(x, self.centres(x))
            wa = np.einsum("nij,nj->ni", self.w_arts, r)
            ra = float(np.sum(wa * wa))
        y = self.y_of(x)
        return float(np.sum(rh * rh)), ra, float(self.prior_weight**2 * (y @ y))

    def cost(self, x: NDArray[np.float64]) -> float:
        """The objective every stage is judged by: data χ² plus the prior, points at their best."""
        return float(sum(self.split(x)))

    @functools.cached_property
    def _batch(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Every reading in one array (hole 0s, hole 1s, articulations), and Q.

        Q (3N, 3N) maps the articulations' tips to their whitened residuals with
        every place's point at its best: r = W (p − c(p)) is linear in p.
        """
        q = self.holes.q0, self.holes.q1
        if self.arts is None:
            return np.vstack(q), np.zeros((0, 0))
        n = self.arts.n_readings
        basis = np.eye(3 * n).reshape(3 * n, n, 3)  # every unit tip displacement
        info = self._info()
        c = self.arts.centres_many(basis, info)  # (3N, K, 3)
        moved = basis - c[:, self.arts.place]  # residuals of each unit displacement
        white = np.einsum("nij,bnj->bni", self.w_arts, moved).reshape(3 * n, 3 * n)
        return np.vstack((*q, self.arts.q)), white.T

    def cost_many(self, xs: NDArray[np.float64]) -> NDArray[np.float64]:
        """:meth:`cost` for P parameter vectors (P, 29) in one batched evaluation."""
        q, white = self._batch
        p, z = kinematics_many(xs, q, self.holes.beta_deg)
        m2 = 2 * self.holes.n_locations
        t = terms_many(xs[:, INDEX_D], p[:, :m2], z[:, :m2])
        rh = np.einsum("mij,pmj->pmi", self.w_holes, t)
        out = np.einsum("pmi,pmi->p", rh, rh)
        if self.arts is not None:
            ra = p[:, m2:].reshape(xs.shape[0], -1) @ white.T
            out = out + np.einsum("pi,pi->p", ra, ra)
        y = (xs[:, self.free] - self.x_nominal[self.free]) / self.scales
        return out + self.prior_weight**2 * np.einsum("pi,pi->p", y, y)

    def residuals_and_jacobian(
        self, theta: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Whitened residuals and Jacobian in θ = (y, c): holes, articulations, then the prior."""
        n, nc = self.n_free, self.n_centres
        y = theta[:n]
        x = self.x_of(y)
        r, j = self.holes.residuals_and_jacobian(x)
        m = self.holes.n_locations
        rh = np.einsum("mij,mj->mi", self.w_holes, r.reshape(m, N_TERMS)).ravel()
        jh = np.einsum(
            "mij,mjk->mik", self.w_holes, j.reshape(m, N_TERMS, -1)[:, :, self.free] * self.scales
        ).reshape(m * N_TERMS, n)
        rows_r = [rh]
        rows_j = [np.hstack((jh, np.zeros((jh.shape[0], nc))))]
        if self.arts is not None:
            c = theta[n:].reshape(-1, 3)
            ra, dp = self.arts.residuals_and_jacobian(x, c)
            na = self.arts.n_readings
            rows_r.append(np.einsum("nij,nj->ni", self.w_arts, ra).ravel())
            ja = np.einsum("nij,njk->nik", self.w_arts, dp[:, :, self.free] * self.scales)
            jc = np.zeros((na, 3, nc))
            for axis in range(3):  # d r / d c_place = −W
                jc[np.arange(na), :, 3 * self.arts.place + axis] = -self.w_arts[:, :, axis]
            rows_j.append(np.concatenate((ja, jc), axis=2).reshape(3 * na, n + nc))
        rows_r.append(self.prior_weight * y)
        rows_j.append(np.hstack((self.prior_weight * np.eye(n), np.zeros((n, nc)))))
        return np.concatenate(rows_r), np.vstack(rows_j)

    def theta_of(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """θ = (y, c) for ``x`` with every place's point at its best."""
        return np.concatenate((self.y_of(x), self.centres(x).ravel()))
