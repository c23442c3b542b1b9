"""Gross errors: found with a robust scale, left out of the fit, and the rest judged.

A wrong hole, a ball not seated, a ball lifted out of the cone seat: none is
noise, and a least-squares fit that keeps one is pulled by it (and inflates
any noise estimated from its residuals). Each record of a session (a hole
pair, an articulation) is scored by its whitened residual at the current fit,
``s² = |W r|²`` (W from the physical noise model, :mod:`.noise`), which at a
consistent fit follows χ² with 3 degrees of freedom (a hole pair's distance
and two cross components; an articulation's tip, corrected for the share of
its place's point it pulled). The scores are divided by a robust scale (their
median over the median of χ²₃, which a minority of gross errors cannot move),
and a record whose scaled score exceeds the χ² quantile ``1 − α/N``
(:data:`FALSE_ALARM` over the N records) is a gross error. The fit is
repeated without the gross errors and every record scored again at the new
fit, so that one wrongly suspected while a gross error still pulled the fit
comes back, until the set stops changing (:func:`screen`).

What is left must be consistent with the noise model (:func:`consistency`):
its χ² within the band its degrees of freedom allow (:func:`chi2_band`),
widened for the statistical uncertainty of a repeatability measured by few
repeats, and no more than :data:`MAX_EXCLUDED_SHARE` of the records out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2 as chi2_dist

from idcmm.calibration.solver.articulation import ArticulationCost
from idcmm.calibration.solver.cost import FixtureCost, kinematics
from idcmm.calibration.solver.estimate import (
    first_guess,
    needs_estimate,
    repeatability_from_residuals,
)
from idcmm.calibration.solver.fit import Chi2, FitData
from idcmm.calibration.solver.noise import NoiseModel
from idcmm.calibration.solver.stages import run_lm
from idcmm.calibration.solver.weighted import Problem, inverse_sqrt

#: Chance that a session with no gross error loses a record to the test (all records).
FALSE_ALARM = 0.01
#: Degrees of freedom of one record's score.
RECORD_DOF = 3
#: How many of its own standard deviations a χ² may stray from its dof (on a log scale).
BAND_SIGMAS = 3.0
#: Rounds of fit, score and exclude before giving up on a stable set.
MAX_ROUNDS = 8
#: More excluded than this share of the records: not mistakes but a wrong model or session.
MAX_EXCLUDED_SHARE = 0.2


def robust_chi2_scale(scores: NDArray[np.float64], dof: int = RECORD_DOF) -> float:
    """√(median(s²) / median(χ²_dof)): the noise's scale as the majority of records see it."""
    if scores.size == 0:
        return 1.0
    return math.sqrt(float(np.median(scores)) / float(chi2_dist.median(dof)))


def threshold(n_records: int) -> float:
    """The scaled score above which one of ``n_records`` is a gross error."""
    return float(chi2_dist.isf(FALSE_ALARM / max(n_records, 1), RECORD_DOF))


def chi2_band(dof: int, *, estimated_share: float = 0.0, noise_dof: int = 0) -> tuple[float, float]:
    """The χ² a consistent fit may have: ``dof · exp(±k σ)`` with ``σ² = 2/dof + 2f²/ν``.

    ``2 / dof`` is the relative variance of χ² itself; a noise model whose
    share ``f`` of the variance was measured with ``ν`` degrees of freedom
    (the repeats) adds ``2 f² / ν``, the relative variance of that estimate.
    ``k`` is :data:`BAND_SIGMAS`.
    """
    d = max(int(dof), 1)
    var = 2.0 / d
    if estimated_share > 0 and noise_dof > 0:
        var += 2.0 * estimated_share**2 / noise_dof
    half = BAND_SIGMAS * math.sqrt(var)
    return d * math.exp(-half), d * math.exp(half)


# ----------------------------------------------------------------------- scores
def hole_pair_scores(
    x: NDArray[np.float64], holes: FixtureCost, noise: NoiseModel, weights_at: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Each hole pair's whitened score ``s² = |W r|²`` (M,) under the model ``x``."""
    w = inverse_sqrt(noise.hole_covariance(holes.reading_jacobian(weights_at)))
    r = np.einsum("mij,mj->mi", w, holes.terms(x))
    return np.sum(r * r, axis=1)


def articulation_scores(
    x: NDArray[np.float64],
    arts: ArticulationCost,
    inliers: NDArray[np.bool_],
    noise: NoiseModel,
    weights_at: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Each articulation's whitened score (N,) about its place's point from the inliers.

    The point is the weighted mean of the place's inlier tips; an inlier pulled
    it by its share (about 1/n), so its score is divided by ``1 − h`` and an
    excluded one's by ``1 + h`` (h its weight's share), making both χ²₃ at a
    consistent fit. A place with fewer than two inliers scores every record as
    a gross error (``inf``): it has nothing left to be compared with.
    """
    w = inverse_sqrt(noise.tip_covariance(arts.reading_jacobian(weights_at)))
    info = np.transpose(w, (0, 2, 1)) @ w
    p, _, _, _ = kinematics(x, arts.q, arts.beta_deg, derivatives=False)
    out = np.full(arts.n_readings, np.inf)
    for k in range(arts.n_places):
        mine = np.flatnonzero(arts.place == k)
        good = mine[inliers[mine]]
        if good.size < 2:
            continue
        a = np.sum(info[good], axis=0)
        c = np.linalg.solve(a, np.einsum("nij,nj->i", info[good], p[good]))
        r = np.einsum("nij,nj->ni", w[mine], p[mine] - c)
        h = np.trace(np.linalg.solve(a[None], info[mine]), axis1=1, axis2=2) / 3.0
        s2 = np.sum(r * r, axis=1)
        out[mine] = np.where(inliers[mine], s2 / np.maximum(1.0 - h, 1e-6), s2 / (1.0 + h))
    return out


# ------------------------------------------------------------------------- screen
@dataclass(frozen=True)
class Screen:
    """The outcome of the robust screening: who is in, the scores, the fit and noise they give.

    Scores are the raw ``s²`` at the last fit; ``scale`` the robust scale and
    ``limit`` the scaled score above which a record is out. ``noise`` is the
    model the last fit was weighted with (its repeatability estimated from
    the inliers' residuals when no repeats measured it).
    """

    holes_in: NDArray[np.bool_]
    arts_in: NDArray[np.bool_]
    hole_scores: NDArray[np.float64]
    art_scores: NDArray[np.float64]
    scale: float
    limit: float
    rounds: int
    stable: bool
    x: NDArray[np.float64]
    noise: NoiseModel
    chi2: Chi2

    @property
    def n_excluded(self) -> int:
        return int(np.count_nonzero(~self.holes_in) + np.count_nonzero(~self.arts_in))

    @property
    def n_records(self) -> int:
        return int(self.holes_in.size + self.arts_in.size)

    def sigma(self, s2: float) -> float:
        """A score as the RMS of its record's rows in robust standard deviations."""
        return math.sqrt(s2 / RECORD_DOF) / self.scale if math.isfinite(s2) else math.inf


def subset(data: FitData, holes_in: NDArray[np.bool_], arts_in: NDArray[np.bool_]) -> FitData:
    """The data with only the inlier records (a place with fewer than two left drops out)."""
    holes = FixtureCost.build(
        data.holes.q0[holes_in], data.holes.q1[holes_in], beta_deg=data.holes.beta_deg
    )
    if data.arts is None:
        return FitData(holes, None)
    by_place = {}
    for k, pid in enumerate(data.arts.places):
        keep = (data.arts.place == k) & arts_in
        if np.count_nonzero(keep) >= 2:
            by_place[pid] = data.arts.q[keep]
    arts = ArticulationCost.build(by_place, beta_deg=data.arts.beta_deg) if by_place else None
    return FitData(holes, arts)


def screen(
    data: FitData,
    x_nominal: NDArray[np.float64],
    free: NDArray[np.int64],
    noise: NoiseModel,
    *,
    prior_weight: float = 1.0,
) -> Screen:
    """Fit, score, exclude and fit again until the excluded set is stable (module docstring).

    Every round fits the inliers by least squares from the last round's
    solution; an unmeasured repeatability is estimated anew from the inliers'
    residuals each round.
    """
    n_arts = data.arts.n_readings if data.arts is not None else 0
    holes_in = np.ones(data.holes.n_locations, dtype=bool)
    arts_in = np.ones(n_arts, dtype=bool)
    limit = threshold(holes_in.size + n_arts)
    x = x_nominal.copy()
    estimate = needs_estimate(noise)
    if estimate:
        noise = first_guess(noise)
    stable, rounds = False, 0
    while rounds < MAX_ROUNDS and not stable:
        rounds += 1
        sub = subset(data, holes_in, arts_in)
        problem = Problem.build(
            sub.holes, sub.arts, x_nominal, x_nominal, free, noise, prior_weight=prior_weight
        )
        x = run_lm(problem, x).x
        for _ in range(2 if estimate else 0):  # from the inliers only, as the fit settles
            noise, problem = repeatability_from_residuals(problem, x)
            x = run_lm(problem, x).x
        hs = hole_pair_scores(x, data.holes, noise, x_nominal)
        ars = (
            articulation_scores(x, data.arts, arts_in, noise, x_nominal)
            if data.arts is not None
            else np.zeros(0)
        )
        every = np.concatenate((hs, ars))
        scale = robust_chi2_scale(every[np.isfinite(every)])
        new_h, new_a = hs / scale**2 <= limit, ars / scale**2 <= limit
        stable = np.array_equal(new_h, holes_in) and np.array_equal(new_a, arts_in)
        holes_in, arts_in = new_h, new_a
    h, a, prior = problem.split(x)
    return Screen(
        holes_in, arts_in, hs, ars, scale, limit, rounds, stable, x, noise,
        Chi2(h, a, prior, problem.dof),
    )  # fmt: skip


# -------------------------------------------------------------------- consistency
@dataclass(frozen=True)
class Consistency:
    """Whether what is left agrees with the noise model, and why not."""

    chi2: float
    dof: int
    band: tuple[float, float]
    excluded: int
    records: int
    reasons: tuple[str, ...]
    #: What is worth saying but refuses nothing (a low χ² under an assumed resolution).
    notes: tuple[str, ...] = ()

    @property
    def consistent(self) -> bool:
        return not self.reasons

    def to_json(self) -> dict[str, object]:
        return {
            "consistent": self.consistent,
            "chi2": self.chi2,
            "degrees_of_freedom": self.dof,
            "band": list(self.band),
            "excluded": self.excluded,
            "records": self.records,
            "reasons": list(self.reasons),
        }


def consistency(found: Screen, *, counts_recorded: bool = True) -> Consistency:
    """Judge the screened fit: its χ² within its band, few records excluded, a stable set.

    A χ² below the band refuses only when the session recorded its arm's
    counts per revolution; with assumed counts it is a note (``notes``).
    """
    noise, chi2 = found.noise, found.chi2
    if noise.repeatability_measured:
        band = chi2_band(
            chi2.dof, estimated_share=noise.estimated_share(), noise_dof=noise.repeat_dof
        )
    else:  # estimated from these residuals: χ² = dof unless the resolution alone is too much
        band = chi2_band(chi2.dof)
    reasons = []
    if chi2.data > band[1]:
        reasons.append(
            f"chi-squared {chi2.data:.1f} on {chi2.dof} degrees of freedom is above the "
            f"{band[1]:.1f} the noise model allows: the readings scatter more than the "
            f"repeats and the encoders explain (unmodelled errors, or mistakes too small to name)"
        )
    notes = []
    if chi2.data < band[0]:
        low = (
            f"chi-squared {chi2.data:.1f} on {chi2.dof} degrees of freedom is below the "
            f"{band[0]:.1f} the noise model allows: the readings scatter less than the "
            "encoders' resolution and the repeats say"
        )
        if counts_recorded:  # the arm's own figures contradict its readings
            reasons.append(low + " (wrong counts per revolution in the session header?)")
        else:  # an assumed resolution only overstates the noise: say so, do not refuse
            notes.append(low + " (the counts per revolution were assumed, not recorded)")
    if found.n_excluded > MAX_EXCLUDED_SHARE * found.n_records:
        reasons.append(
            f"{found.n_excluded} of {found.n_records} records stand out: more than mistakes "
            "(a wrong nominal model, fixture or session?)"
        )
    if not found.stable:
        reasons.append(f"the excluded records did not settle in {found.rounds} rounds")
    return Consistency(
        chi2.data, chi2.dof, band, found.n_excluded, found.n_records, tuple(reasons), tuple(notes)
    )
