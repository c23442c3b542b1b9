"""Single-point articulation constraints: every articulation at one place puts the tip at one point.

The two holes of the fixture are parallel, so pairs of insertions never tilt
the stylus: the tip offset along the stylus (``hz``) and how the tip offset
trades against the wrist's offsets stay unseen. A conical seat sees them: the
tip rests in the seat at place ``k`` and the arm swings through articulations
``i`` (the stylus tilted in several directions, the wrist normal and turned
over), so every articulation's tip ``p_ki`` must be the same unknown point
``c_k``. The residuals are

    r_ki = p_ki(x) − c_k          (mm, three per articulation)

with ``c_k`` a nuisance unknown per place (three each: the degrees of freedom
that the place takes are counted by the solver that estimates them). Given
``x``, the best ``c_k`` is the (weighted) mean of the place's tips, which is
what :meth:`ArticulationCost.centres` returns and what SPSA uses.

A rigid motion of the base frame moves every ``c_k`` with the tips, so these
residuals, like the hole pairs', cannot see ``d1`` and ``e1``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from idcmm.calibration.model import N_JOINTS, N_PARAMETERS, SLICE_E, SLICE_F
from idcmm.calibration.solver.cost import check_readings, kinematics, kinematics_many


@dataclass(frozen=True)
class ArticulationCost:
    """Tips of the articulations at K places as functions of the 29-vector.

    ``q`` (N, 5) are the readings of every articulation, ``place`` (N,) the
    index 0…K−1 of each one's place (``places`` holds the session's place ids
    in that order). Every place has at least two articulations.
    """

    q: NDArray[np.float64]
    place: NDArray[np.int64]
    places: tuple[int, ...]
    beta_deg: tuple[float, ...] = (0.0,) * N_JOINTS

    @classmethod
    def build(
        cls,
        readings_by_place: Mapping[int, ArrayLike],
        *,
        beta_deg: Sequence[float] | None = None,
    ) -> ArticulationCost:
        """From readings (n, 5) per place id; refuses a place with fewer than 2."""
        ids = sorted(int(k) for k in readings_by_place)
        blocks = []
        index = []
        for k, pid in enumerate(ids):
            q = check_readings(f"place {pid}", readings_by_place[pid])
            if q.shape[0] < 2:
                raise ValueError(
                    f"place {pid}: an articulation constraint needs at least 2 articulations, "
                    f"got {q.shape[0]}"
                )
            blocks.append(q)
            index.append(np.full(q.shape[0], k, dtype=np.int64))
        beta = tuple(float(b) for b in beta_deg) if beta_deg is not None else (0.0,) * N_JOINTS
        q_all = np.vstack(blocks) if blocks else np.zeros((0, N_JOINTS))
        place = np.concatenate(index) if index else np.zeros(0, dtype=np.int64)
        return cls(q_all, place, tuple(ids), beta)

    @property
    def n_places(self) -> int:
        return len(self.places)

    @property
    def n_readings(self) -> int:
        return int(self.q.shape[0])

    def points(self, x: ArrayLike) -> NDArray[np.float64]:
        """Tips (N, 3) in mm."""
        p, _, _, _ = kinematics(np.asarray(x, float), self.q, self.beta_deg, derivatives=False)
        return p

    def centres(
        self, points: NDArray[np.float64], info: NDArray[np.float64] | None = None
    ) -> NDArray[np.float64]:
        """The best point of each place (K, 3) for these tips: the mean, or weighted by ``info``.

        ``info`` (N, 3, 3) are the articulations' weight matrices WᵀW; the
        minimiser of Σ |W_i (p_i − c)|² is (Σ WᵢᵀWᵢ)⁻¹ Σ WᵢᵀWᵢ p_i.
        """
        k = self.n_places
        if info is None:
            sums = np.zeros((k, 3))
            np.add.at(sums, self.place, points)
            return sums / np.bincount(self.place, minlength=k)[:, None]
        a = np.zeros((k, 3, 3))
        b = np.zeros((k, 3))
        np.add.at(a, self.place, info)
        np.add.at(b, self.place, np.einsum("nij,nj->ni", info, points))
        return np.asarray(np.linalg.solve(a, b[:, :, None])[:, :, 0], dtype=np.float64)

    def centres_many(
        self, points: NDArray[np.float64], info: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """:meth:`centres` for P sets of tips (P, N, 3) at once: (P, K, 3)."""
        k = self.n_places
        a = np.zeros((k, 3, 3))
        np.add.at(a, self.place, info)
        onehot = np.zeros((k, self.n_readings))
        onehot[self.place, np.arange(self.n_readings)] = 1.0
        b = np.einsum("kn,nij,pnj->pki", onehot, info, points)
        return np.einsum("kij,pkj->pki", np.linalg.inv(a), b)

    def residuals(self, x: ArrayLike, centres: ArrayLike | None = None) -> NDArray[np.float64]:
        """r_i = p_i − c_place(i) (N, 3) in mm; ``centres`` default to the place means."""
        p = self.points(x)
        c = self.centres(p) if centres is None else np.asarray(centres, dtype=np.float64)
        return p - c[self.place]

    def residuals_and_jacobian(
        self, x: ArrayLike, centres: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Residuals (N, 3) and their derivatives (N, 3, 29) by the arm's parameters.

        The derivative by the centre of the residual's own place is −I (and 0
        by every other place's), which the solver adds itself.
        """
        v = np.asarray(x, dtype=np.float64)
        p, _, dp, _ = kinematics(v, self.q, self.beta_deg)
        assert dp is not None
        c = np.asarray(centres, dtype=np.float64)
        return p - c[self.place], dp

    def points_many(self, xs: NDArray[np.float64]) -> NDArray[np.float64]:
        """Tips (P, N, 3) for P parameter vectors (P, 29): SPSA's batched path."""
        p, _ = kinematics_many(xs, self.q, self.beta_deg)
        return p

    def reading_jacobian(self, x: ArrayLike) -> NDArray[np.float64]:
        """Derivatives (N, 3, 5) of each tip by its five readings, per degree (d/dθ = f · d/de)."""
        v = np.asarray(x, dtype=np.float64)
        if v.shape != (N_PARAMETERS,):
            raise ValueError(f"`x` must have shape ({N_PARAMETERS},), got {v.shape}")
        _, _, dp, _ = kinematics(v, self.q, self.beta_deg)
        assert dp is not None
        return dp[:, :, SLICE_E] * v[SLICE_F]

    def spread(self, x: ArrayLike) -> NDArray[np.float64]:
        """Per place (K,): the largest tip deviation from the place's mean (mm)."""
        d = np.linalg.norm(self.residuals(x), axis=1)
        out = np.zeros(self.n_places)
        np.maximum.at(out, self.place, d)
        return out
