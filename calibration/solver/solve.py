"""Turn paired fixture insertions into a calibrated model: SPSA, least squares, or both.

Methods (one :class:`scipy.optimize.OptimizeResult` for each; see :func:`fit`):

* ``spsa`` — the paper's SPSA (Eqs. 13–16: R = 2e-6, C = the standard
  deviation of the repeated hole-distance measurements, B = 0.1 K, K = 700)
  on the identifiable unknowns, with the Eq. 12 cost and
  :data:`~.cost.DEFAULT_WEIGHTS`. ``paper=True`` runs it exactly as the paper
  did instead: all 29 unknowns free, only D bounded (to the fixture bounds).
  ``tuned=True`` switches on options of :mod:`.spsa` (per-unknown scaling,
  gain calibration, blocking; gradient averaging measured worse per
  evaluation here, so it stays at 1) on the noise-normalised cost.
* ``lm`` — ``scipy.optimize.least_squares`` on the residual vector weighted
  by the measured noise (:class:`TermNoise`, from the session's repeat
  records): each location's terms are whitened by the covariance that the
  repeats' joint-reading scatter gives them at that pose (or, without repeats,
  divided by per-term figures), with the analytic Jacobian of :mod:`.cost`, plus a weak
  prior toward the nominal: one extra residual per free unknown,
  ``(x − x_nominal) / σ_prior`` with ``σ_prior`` =
  :data:`~.identify.PARAMETER_SCALES` (1 mm, 1°, 0.01, ...) scaled by
  ``1 / prior_weight``. The fixture cannot see some directions at all and
  others only faintly (joints 2 and 3 are nearly parallel); without the prior
  the faint ones amplify noise into unphysical values (on the paper preset:
  α1 off by 87° and d4 by 650 mm, a model that fits the one-plate design but
  is 80–370× the noise floor on a second plate height; see the benchmark).
* ``spsa+lm`` (default) — the paper's SPSA, then least squares from its
  result. The stages are reported separately.

Unknowns the fixture cannot determine (:mod:`.identify`) are held at their
nominal values unless ``paper=True``; ``fix`` adds more. D is the fixture's
certified distance and held unless ``free_hole_distance``.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import OptimizeResult, least_squares

from idcmm.calibration.model import INDEX_D, N_PARAMETERS, PARAMETER_NAMES, KinematicModel
from idcmm.calibration.session import Session
from idcmm.calibration.simulation.virtual_arm import PAPER_NOISE_DEG
from idcmm.calibration.solver.articulation import ArticulationCost
from idcmm.calibration.solver.cost import FixtureCost, hole_distance_errors
from idcmm.calibration.solver.identify import (
    NULL_TOL,
    NUMERIC_TOL,
    PARAMETER_SCALES,
    REASONS,
    Identifiability,
    analyse,
    covariance,
    perfect_fit_partner,
    scale_observability,
)
from idcmm.calibration.solver.noise import noise_from_session
from idcmm.calibration.solver.spsa import ALPHA, minimize_spsa
from idcmm.calibration.solver.weighted import Problem, inverse_sqrt, propagate
from idcmm.calibration.uncertainty import CalibrationCovariance, noise_as_weighted
from idcmm.calibration.verify import spat_test

log = logging.getLogger(__name__)

Method = Literal["spsa", "lm", "spsa+lm"]
METHODS: tuple[str, ...] = ("spsa", "lm", "spsa+lm")

#: The paper's SPSA gains (Section 4): R after trial runs, K iterations.
PAPER_R = 2e-6
PAPER_ITERATIONS = 700


@dataclass(frozen=True)
class TermNoise:
    """Standard deviation of each residual term for one location, as measured.

    ``distance_mm``: of D − |p⁰ − p¹|; ``cross``: of each in-plane component
    of z⁰ × z¹ (radians); ``dot``: of 1 − z⁰·z¹, which is second order in the
    misalignment (≈ cross² / 2), floored there so that it never dominates.
    """

    distance_mm: float
    cross: float
    dot: float
    source: str
    #: Standard deviation of each joint's reading from one insertion to the next
    #: (degrees), when repeats measured it; least squares then whitens each
    #: location's residuals by the covariance this noise gives them there.
    joint_deg: tuple[float, ...] | None = None

    def whitening(self, cost: FixtureCost, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Per-location matrices W (M, 5, 5) with W r ~ N(0, I) for the terms r.

        With ``joint_deg``: the covariance of each location's five terms is
        ``G diag(σ²) Gᵀ`` (G from :meth:`FixtureCost.reading_jacobian` at ``x``);
        W is its inverse square root on the directions the noise reaches (the
        cross product along the axis and the second-order dot term carry none,
        and get a zero row). Without: diag(1/σ) of the per-term figures.
        """
        m = cost.n_locations
        if self.joint_deg is None:
            return np.broadcast_to(np.diag(1.0 / self.sigmas()), (m, 5, 5))
        return inverse_sqrt(propagate(cost.reading_jacobian(x), self.joint_deg))

    def sigmas(self) -> NDArray[np.float64]:
        return np.array([self.distance_mm, self.dot, self.cross, self.cross, self.cross])

    def weights(self) -> NDArray[np.float64]:
        return 1.0 / self.sigmas() ** 2

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_repeats(
        cls,
        x: NDArray[np.float64],
        r0: NDArray[np.float64],
        r1: NDArray[np.float64],
        beta_deg: Sequence[float],
    ) -> TermNoise | None:
        """From repeated measurements of one fixed placement (the paper's 16).

        The placement never moves, so the spread of each term over the
        repeats is noise alone; the model's error only shifts their mean.
        """
        k = min(len(r0), len(r1))
        if k < 3:
            return None
        terms = FixtureCost.build(r0[:k], r1[:k], beta_deg=beta_deg).terms(x)
        sd = terms.std(axis=0, ddof=1)
        # z0 x z1 has two components in the plane across the axis; the third is ~0
        cross = float(np.sqrt(np.sum(sd[2:] ** 2) / 2.0))
        if not (sd[0] > 0 and cross > 0):
            return None
        dot = max(float(sd[1]), cross**2 / 2.0)
        # each hole's readings scatter about their own mean; pool the two variances
        joint = np.sqrt((r0[:k].var(axis=0, ddof=1) + r1[:k].var(axis=0, ddof=1)) / 2.0)
        joint_sd = tuple(float(v) for v in joint) if np.all(joint > 0) else None
        return cls(float(sd[0]), cross, dot, f"{k} repeat pairs", joint_sd)


#: Used when a session has no repeat records: the paper preset's figures.
DEFAULT_NOISE = TermNoise(distance_mm=0.03, cross=1.5e-4, dot=1.5e-4**2 / 2, source="default")


@dataclass
class Stage:
    """One optimiser's run inside a fit, for the report."""

    method: str
    cost_before: float
    cost_after: float
    nit: int
    nfev: int
    wall_s: float
    success: bool
    message: str
    history: list[float] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "cost_before": self.cost_before,
            "cost_after": self.cost_after,
            "iterations": self.nit,
            "evaluations": self.nfev,
            "wall_s": self.wall_s,
            "success": self.success,
            "message": self.message,
            "settings": self.settings,
        }


#: Held by construction: no fixture sees a rigid motion of the base frame.
RIGID_MOTION: tuple[str, ...] = ("d1", "e1")
#: Why a parameter is held before any analysis (for reports).
HELD_REASONS: dict[str, str] = {
    "d1": REASONS["d1"],
    "e1": REASONS["e1"],
    "hz": "the tip sliding along the stylus: the holes are parallel and the session has "
    "no articulations (cone-seat records) that would tilt the stylus",
    "D": "the fixture's certified hole distance",
}

#: SPSA in the whitened Gauss–Newton coordinates (see :func:`run_spsa_whitened`): the
#: first step's gain r_1, the perturbation C and the stability constant B of
#: r_k = R / (B + k)^0.602 (R follows from r_1). Chosen on sessions of seeds 100–101,
#: not on the benchmark's.
WHITENED_SPSA_GAINS: dict[str, float] = {"first_gain": 0.03, "C": 0.5, "B": 500.0}
#: Eq. 16's box in those coordinates: each direction within this many prior scales
#: (mm, degrees, 0.01) of the start. SPSA's gradient noise grows with the distance
#: to the optimum and spreads over every direction; unbounded, it throws the
#: directions the data sees least tens of degrees out, where the arm is nothing
#: like the nominal and the run never comes back.
WHITENED_SPSA_BOX = 3.0

#: Least squares stops when a step changes the cost by less than this fraction of
#: itself (with χ² ≈ the degrees of freedom, far below the noise's own ±√(2·dof)).
LM_TOLERANCE = 1e-8
LM_MAX_EVALUATIONS = 100


def choose_free(
    cost: FixtureCost,
    x_nominal: NDArray[np.float64],
    *,
    fix: Sequence[str] = (),
    free_hole_distance: bool = False,
    arts: ArticulationCost | None = None,
) -> tuple[list[int], Identifiability, list[str]]:
    """The unknowns to estimate, the analysis, and what was held by construction.

    Held before any analysis: the rigid motions ``d1`` and ``e1``, ``hz``
    while there are no articulations, D unless ``free_hole_distance``, and
    ``fix``. The SVD analysis then holds what else the data cannot see.
    """
    unknown = [f for f in fix if f not in PARAMETER_NAMES]
    if unknown:
        raise ValueError(
            f"`fix`: unknown parameter name(s) {', '.join(unknown)}; "
            f"expected names from {', '.join(PARAMETER_NAMES)}"
        )
    by_construction = [*RIGID_MOTION]
    if arts is None:
        by_construction.append("hz")
    if not free_hole_distance:
        by_construction.append("D")
    held = set(fix) | set(by_construction)
    candidates = [i for i, n in enumerate(PARAMETER_NAMES) if n not in held]
    ident = identifiability(cost, x_nominal, candidates, arts=arts)
    free = [i for i in candidates if PARAMETER_NAMES[i] not in ident.to_fix]
    return free, ident, by_construction


def identifiability(
    cost: FixtureCost,
    x: NDArray[np.float64],
    candidates: Sequence[int],
    *,
    null_tol: float = NULL_TOL,
    arts: ArticulationCost | None = None,
) -> Identifiability:
    """SVD analysis of the structural Jacobian at ``x``, on readings ``x`` fits perfectly.

    See :func:`.identify.perfect_fit_partner`: the session's placements, the
    misfit removed, so that invariances are exact nulls and not noise-sized.
    Articulations add their tip Jacobians less each place's mean (what moves
    every tip of a place alike only moves its unknown point), in mm.
    """
    q1 = perfect_fit_partner(x, cost.q0, cost.q1, cost.beta_deg)
    ideal = FixtureCost.build(cost.q0, q1, weights=cost.weights, beta_deg=cost.beta_deg)
    _, jac = ideal.residuals_and_jacobian(x, structural=True)
    if arts is not None:
        _, dp = arts.residuals_and_jacobian(x, np.zeros((arts.n_places, 3)))
        mean = np.zeros((arts.n_places, 3, N_PARAMETERS))
        np.add.at(mean, arts.place, dp)
        mean /= np.bincount(arts.place)[:, None, None]
        jac = np.vstack((jac, (dp - mean[arts.place]).reshape(-1, N_PARAMETERS)))
    return analyse(jac, candidates, null_tol=null_tol)


def _embed(x_base: NDArray[np.float64], free: Sequence[int], ys: NDArray[np.float64]) -> Any:
    out = np.repeat(x_base[None, :], ys.shape[0], axis=0)
    out[:, free] = ys
    return out


def run_spsa(
    cost: FixtureCost,
    x_start: NDArray[np.float64],
    free: Sequence[int],
    *,
    iterations: int = PAPER_ITERATIONS,
    R: float = PAPER_R,
    C: float,
    bounds: Sequence[tuple[float | None, float | None]] | None = None,
    tuned: bool = False,
    noise: TermNoise = DEFAULT_NOISE,
    rng: np.random.Generator | None = None,
) -> OptimizeResult:
    """SPSA on the unknowns ``free`` of the 29, others held at ``x_start``.

    Paper gains by default; ``tuned`` runs SPSA with scaling (in units of
    :data:`PARAMETER_SCALES`), gain calibration (first step 0.05 of those
    units) and blocking on the noise-normalised cost.
    """
    idx = list(free)
    objective = cost
    options: dict[str, Any] = {"R": R, "C": C}
    if tuned:
        objective = cost.with_weights(noise.weights())
        options = {
            "C": 0.01,
            "scale": PARAMETER_SCALES[idx],
            "gain_step": 0.05,
            "average": 1,
            "blocking": True,
        }

    def many(ys: NDArray[np.float64]) -> Any:
        return objective.cost_many(_embed(x_start, idx, ys))

    res = minimize_spsa(
        many,
        x_start[idx],
        iterations=iterations,
        bounds=bounds,
        rng=rng,
        vectorized=True,
        **options,
    )
    x = x_start.copy()
    x[idx] = res.x
    res.x = x
    res.settings["tuned"] = tuned
    return res


def run_lm(
    problem: Problem,
    x_start: NDArray[np.float64],
    *,
    d_bounds: tuple[float, float] | None = None,
    max_nfev: int | None = None,
) -> OptimizeResult:
    """Least squares on the whitened residuals of ``problem`` (:mod:`.weighted`), from ``x_start``.

    The unknowns are the free parameters (scaled) and every place's point;
    the points start at their best for ``x_start``, so the run starts at
    ``problem.cost(x_start)`` and, accepting only steps that lower it, ends
    at or below it. It stops at the noise level (:data:`LM_TOLERANCE`).
    The result carries ``x`` (29), ``fun`` (the objective), ``chi2`` (data
    part), ``covariance`` of ``x[free]`` (points marginalised) and
    ``residual_variance`` (χ² per degree of freedom, points counted).
    """
    n = problem.n_free
    cache: dict[bytes, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}

    def evaluate(theta: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        key = theta.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = problem.residuals_and_jacobian(theta)
        return cache[key]

    theta0 = problem.theta_of(x_start)
    kwargs: dict[str, Any] = {"method": "lm"}
    d_pos = np.flatnonzero(problem.free == INDEX_D)
    if d_bounds is not None and d_pos.size:
        lo = np.full(theta0.size, -np.inf)
        hi = np.full(theta0.size, np.inf)
        k = int(d_pos[0])
        sc = problem.scales[k]
        lo[k] = (d_bounds[0] - problem.x_nominal[INDEX_D]) / sc
        hi[k] = (d_bounds[1] - problem.x_nominal[INDEX_D]) / sc
        theta0[k] = np.clip(theta0[k], lo[k], hi[k])
        kwargs = {"method": "trf", "bounds": (lo, hi)}
    res = least_squares(
        lambda t: evaluate(t)[0],
        theta0,
        jac=lambda t: evaluate(t)[1],
        xtol=LM_TOLERANCE,
        ftol=LM_TOLERANCE,
        gtol=LM_TOLERANCE,
        max_nfev=max_nfev or LM_MAX_EVALUATIONS,
        **kwargs,
    )
    x = problem.x_of(res.x[:n])
    r, j = evaluate(res.x)
    chi2 = float(r[: r.size - n] @ r[: r.size - n])
    variance = chi2 / problem.dof
    cov = covariance(j, variance)[:n, :n]
    return OptimizeResult(
        x=x,
        fun=problem.cost(x),
        chi2=chi2,
        nit=int(res.nfev),
        nfev=int(res.nfev),
        njev=int(res.njev or 0),
        status=int(res.status),
        success=bool(res.status > 0),
        message=str(res.message),
        residual_variance=variance,
        covariance=cov * np.outer(problem.scales, problem.scales),
        free=problem.free,
        centres_mm=res.x[n:].reshape(-1, 3),
        settings={
            "method": "lm",
            "prior_weight": problem.prior_weight,
            "tolerance": LM_TOLERANCE,
            "joint_noise_deg": problem.sigma_deg.tolist(),
        },
    )


def gauss_newton_coordinates(
    problem: Problem, x: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(V, s): the whitened, scaled coordinates z = diag(s) Vᵀ (y − y(x)) at ``x``.

    From the Gauss–Newton matrix of the free parameters with every place's
    point eliminated (its Schur complement): in z the objective's curvature is
    the identity in every direction, prior included, so one gain fits all.
    """
    n = problem.n_free
    _, j = problem.residuals_and_jacobian(problem.theta_of(x))
    h = j.T @ j
    hyy = h[:n, :n]
    if problem.n_centres:
        hyc, hcc = h[:n, n:], h[n:, n:]
        hyy = hyy - hyc @ np.linalg.solve(hcc, hyc.T)
    w, v = np.linalg.eigh(0.5 * (hyy + hyy.T))
    return v, np.sqrt(np.maximum(w, problem.prior_weight**2 or 1e-12))


def run_spsa_whitened(
    problem: Problem,
    x_start: NDArray[np.float64],
    *,
    iterations: int = PAPER_ITERATIONS,
    rng: np.random.Generator | None = None,
    gains: dict[str, float] | None = None,
) -> OptimizeResult:
    """SPSA on ``problem.cost`` in the Gauss–Newton coordinates at ``x_start``; keeps its best.

    The paper's recursion (Eqs. 6–10, 15) with :data:`WHITENED_SPSA_GAINS`,
    on z (:func:`gauss_newton_coordinates`), where a unit step means the same
    in every direction. Evaluates only the two perturbed points of each
    iteration and returns the best point evaluated (never worse than the
    start), with ``history`` the lower cost of each iteration's pair.
    """
    v, s = gauss_newton_coordinates(problem, x_start)
    y0 = problem.y_of(x_start)

    def many(zs: NDArray[np.float64]) -> Any:
        return problem.cost_many(problem.xs_of(y0 + (zs / s) @ v.T))

    opts = {**WHITENED_SPSA_GAINS, **(gains or {})}
    first = opts.pop("first_gain")
    opts["R"] = first * (opts["B"] + 1.0) ** ALPHA
    res = minimize_spsa(
        many,
        np.zeros(problem.n_free),
        iterations=iterations,
        rng=rng,
        vectorized=True,
        bounds=[(-WHITENED_SPSA_BOX * v_, WHITENED_SPSA_BOX * v_) for v_ in s],
        evaluate_iterates=False,
        **opts,
    )
    x = problem.x_of(y0 + (res.x_best / s) @ v.T)
    res.x = x
    res.fun = problem.cost(x)
    res.settings.update({"coordinates": "whitened Gauss-Newton at the start", "kept": "best"})
    return res


def fit(
    q0: ArrayLike,
    q1: ArrayLike,
    nominal: KinematicModel,
    *,
    spat: Mapping[int, ArrayLike] | None = None,
    method: str = "spsa+lm",
    paper: bool = False,
    tuned: bool = False,
    hole_distance_mm: float | None = None,
    bounds_mm: tuple[float, float] | None = None,
    fix: Sequence[str] = (),
    free_hole_distance: bool = False,
    noise: TermNoise | None = None,
    spsa_C: float | None = None,
    iterations: int = PAPER_ITERATIONS,
    prior_weight: float = 1.0,
    rng: np.random.Generator | int | None = None,
) -> OptimizeResult:
    """Calibrate ``nominal`` to the paired readings ``q0``, ``q1`` (M, 5) and articulations.

    ``spat`` holds articulation readings (n, 5) per cone-seat place: every
    articulation of a place puts the tip at one unknown point.
    ``hole_distance_mm`` is the fixture's certified D (default: the
    nominal's); ``bounds_mm`` bound D when it is estimated. ``noise`` gives
    the joint noise (from repeats); without its ``joint_deg`` the noise is
    estimated from the residuals. ``spsa_C`` is the paper SPSA's C (default:
    the noise's distance standard deviation). Returns an ``OptimizeResult``
    with ``x`` (29), ``model``, ``stages`` (one :class:`Stage` per optimiser),
    ``free``/``fixed`` (names), ``held_by_construction``, ``identifiability``
    (at the nominal), ``identifiability_at_solution`` (numerically singular
    directions there), ``uncertainty`` (standard uncertainty per free
    unknown), ``predicted_distance_sd_mm``, ``joint_noise`` and
    ``normalised_residuals`` (M, 5). ``success`` is true when every stage
    converged (SPSA: ran its iterations; least squares: met its tolerance).
    """
    if method not in METHODS:
        raise ValueError(f"`method` must be one of {', '.join(METHODS)}, got {method!r}")
    if not isinstance(nominal, KinematicModel):
        raise ValueError("`nominal` must be a KinematicModel")
    if int(iterations) != iterations or iterations < 1:
        raise ValueError(f"`iterations` must be a positive integer, got {iterations!r}")
    if prior_weight < 0:
        raise ValueError(f"`prior_weight` must be non-negative, got {prior_weight!r}")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    x_nom = nominal.to_vector()
    if hole_distance_mm is not None:
        x_nom[INDEX_D] = float(hole_distance_mm)
    if bounds_mm is not None and not bounds_mm[0] <= x_nom[INDEX_D] <= bounds_mm[1]:
        raise ValueError(
            f"`hole_distance_mm` {x_nom[INDEX_D]} lies outside the fixture bounds "
            f"[{bounds_mm[0]}, {bounds_mm[1]}] mm"
        )
    cost = FixtureCost.build(q0, q1, beta_deg=nominal.beta_deg)
    if cost.n_locations < 2:
        raise ValueError(
            f"`q0`/`q1`: need at least 2 complete fixture locations, got {cost.n_locations}"
        )
    arts = ArticulationCost.build(spat, beta_deg=nominal.beta_deg) if spat else None
    noise = noise or DEFAULT_NOISE
    c_value = float(spsa_C) if spsa_C is not None else noise.distance_mm
    free, ident, by_construction = choose_free(
        cost, x_nom, fix=fix, free_hole_distance=free_hole_distance, arts=arts
    )
    d_bounds = bounds_mm if free_hole_distance else None
    lm_free = sorted(free + ([INDEX_D] if free_hole_distance and INDEX_D not in free else []))
    problem, joint_noise = _weighted_problem(cost, arts, x_nom, lm_free, noise, prior_weight)
    stages: list[Stage] = []
    x = x_nom.copy()
    spsa_res: OptimizeResult | None = None
    if method in ("spsa", "spsa+lm"):
        t0 = time.perf_counter()
        if paper or tuned:
            spsa_free = list(range(N_PARAMETERS)) if paper else free
            bounds = None
            if INDEX_D in spsa_free and bounds_mm is not None:
                bounds = [(None, None)] * len(spsa_free)
                bounds[spsa_free.index(INDEX_D)] = (bounds_mm[0], bounds_mm[1])
            spsa_res = run_spsa(
                cost,
                x,
                spsa_free,
                iterations=iterations,
                C=c_value,
                bounds=bounds,
                tuned=tuned,
                noise=noise,
                rng=gen,
            )
            spsa_res.settings["free"] = [PARAMETER_NAMES[i] for i in spsa_free]
            name = "spsa (paper)" if paper else "spsa (tuned)"
            own = cost if paper else cost.with_weights(noise.weights())
            before, after = own(x), own(spsa_res.x)
            objective = "Eq. 13, the paper's weights" if paper else "Eq. 13 / noise"
        else:
            spsa_res = run_spsa_whitened(problem, x, iterations=iterations, rng=gen)
            name, objective = "spsa", OBJECTIVE
            before, after = problem.cost(x), spsa_res.fun
        stages.append(
            Stage(
                name,
                before,
                after,
                spsa_res.nit,
                spsa_res.nfev,
                time.perf_counter() - t0,
                spsa_res.success,
                spsa_res.message,
                [float(v) for v in spsa_res.history],
                {**spsa_res.settings, "objective": objective},
            )
        )
        x = spsa_res.x
    lm_res: OptimizeResult | None = None
    if method in ("lm", "spsa+lm"):
        t0 = time.perf_counter()
        lm_res = run_lm(problem, x, d_bounds=d_bounds)
        stages.append(
            Stage(
                "lm",
                problem.cost(x),
                lm_res.fun,
                lm_res.nit,
                lm_res.nfev,
                time.perf_counter() - t0,
                lm_res.success,
                lm_res.message,
                [],
                {**lm_res.settings, "objective": OBJECTIVE},
            )
        )
        x = lm_res.x
    if paper and lm_res is None:
        final_free = list(PARAMETER_NAMES)
    else:
        final_free = [PARAMETER_NAMES[i] for i in lm_free]
    idx = np.array([i for i in range(N_PARAMETERS) if PARAMETER_NAMES[i] in final_free])
    if lm_res is not None:
        cov = lm_res.covariance
    else:  # SPSA gives no curvature; take it from the Jacobian at its result
        at = problem if not paper else _weighted_problem(cost, arts, x_nom, idx, noise, 1.0)[0]
        cov = _covariance_at(at, x)
    uncertainty = {PARAMETER_NAMES[i]: float(np.sqrt(cov[k, k])) for k, i in enumerate(idx)}
    predicted = predicted_distance_sd(cost, x, idx, cov)
    normed = cost.with_weights(noise.weights())
    # Near-parallel axes (joints 2 and 3) can be far more parallel on the real arm
    # than on the nominal one: look again at the solution and name what is
    # numerically singular there. Not held: the prior already keeps it in place,
    # and holding it at nominal would bias the directions it couples to.
    at_solution = identifiability(normed, x, list(idx), null_tol=NUMERIC_TOL, arts=arts)
    scale_sv = None
    if free_hole_distance:
        _, jac_after = normed.residuals_and_jacobian(x, structural=True)
        scale_sv = scale_observability(jac_after, x, sorted({*free, INDEX_D}))
    model = KinematicModel.from_vector(x, beta_deg=nominal.beta_deg, arm=nominal.arm)
    last = stages[-1]
    return OptimizeResult(
        x=x,
        fun=last.cost_after,
        nit=sum(s.nit for s in stages),
        nfev=sum(s.nfev for s in stages),
        status=(lm_res or spsa_res).status if (lm_res or spsa_res) is not None else 0,
        success=all(s.success for s in stages),
        message="; ".join(f"{s.method}: {s.message}" for s in stages),
        history=np.array(stages[0].history),
        model=model,
        stages=stages,
        method=method,
        paper=paper,
        free=final_free,
        fixed=[n for n in PARAMETER_NAMES if n not in final_free],
        held_by_construction=by_construction,
        identifiability=ident,
        identifiability_at_solution=at_solution,
        scale_relative_singular_value=scale_sv,
        uncertainty=uncertainty,
        covariance=cov,
        predicted_distance_sd_mm=predicted,
        noise=noise,
        joint_noise=joint_noise,
        articulation_places=arts.n_places if arts is not None else 0,
        articulation_readings=arts.n_readings if arts is not None else 0,
        chi2_split=dict(zip(("holes", "articulations", "prior"), problem.split(x), strict=True)),
        dof=problem.dof,
        normalised_residuals=normed.terms(x) / noise.sigmas(),
    )


#: What the default stages minimise (their cost_before / cost_after), for reports.
OBJECTIVE = "chi-squared of the noise-weighted residuals plus the prior"


def _weighted_problem(
    cost: FixtureCost,
    arts: ArticulationCost | None,
    x_nom: NDArray[np.float64],
    free: Sequence[int],
    noise: TermNoise,
    prior_weight: float,
) -> tuple[Problem, dict[str, Any]]:
    """The weighted problem and where its joint noise came from.

    From repeats when the session has them; otherwise a first least-squares
    fit with the paper's noise level gives χ²/dof, and the noise is scaled so
    that the fit's residuals are what the noise explains.
    """
    if noise.joint_deg is not None:
        problem = Problem.build(
            cost, arts, x_nom, x_nom, free, noise.joint_deg, prior_weight=prior_weight
        )
        return problem, {"joint_deg": list(noise.joint_deg), "source": noise.source}
    guess = (PAPER_NOISE_DEG,) * 5
    problem = Problem.build(cost, arts, x_nom, x_nom, free, guess, prior_weight=prior_weight)
    first = run_lm(problem, x_nom)
    factor = float(np.sqrt(max(first.residual_variance, 1e-12)))
    problem = problem.rescaled(factor)
    return problem, {
        "joint_deg": problem.sigma_deg.tolist(),
        "source": f"estimated from the residuals of a first fit ({problem.dof} degrees of freedom)",
    }


def _covariance_at(problem: Problem, x: NDArray[np.float64]) -> NDArray[np.float64]:
    """Covariance of ``x[free]`` from the Jacobian at ``x`` (points marginalised)."""
    r, j = problem.residuals_and_jacobian(problem.theta_of(x))
    n = problem.n_free
    chi2 = float(r[: r.size - n] @ r[: r.size - n])
    cov = covariance(j, chi2 / problem.dof)[:n, :n]
    return cov * np.outer(problem.scales, problem.scales)


def predicted_distance_sd(
    cost: FixtureCost, x: NDArray[np.float64], idx: NDArray[np.int64], cov: NDArray[np.float64]
) -> float:
    """RMS over the locations of the hole-distance standard uncertainty the parameters imply."""
    _, j = cost.with_weights((1, 0, 0, 0, 0)).residuals_and_jacobian(x)
    g = j[0::5][:, idx]
    if INDEX_D in idx:  # the certified D is what measurements are compared to
        g[:, list(idx).index(INDEX_D)] = 0.0
    var = np.einsum("mi,ij,mj->m", g, cov, g)
    return float(np.sqrt(np.mean(np.maximum(var, 0.0))))


def find_outliers(
    normalised: NDArray[np.float64], locations: Sequence[int], *, threshold: float = 6.0
) -> list[dict[str, Any]]:
    """Locations whose residuals stand out: a bad insertion to re-measure.

    The score of a location is the root-mean-square of its noise-normalised
    residuals (distance and the cross-product components); it is flagged when
    it exceeds ``threshold`` and lies more than ``threshold`` robust standard
    deviations (1.4826 × MAD) above the median score.
    """
    terms = normalised[:, [0, 2, 3, 4]]
    score = np.sqrt(np.mean(terms**2, axis=1))
    med = float(np.median(score))
    mad = 1.4826 * float(np.median(np.abs(score - med))) or 1e-12
    out = []
    for k in np.flatnonzero((score > threshold) & ((score - med) / mad > threshold)):
        out.append(
            {
                "location": int(locations[k]),
                "score": float(score[k]),
                "distance_residual_sigma": float(normalised[k, 0]),
                "message": f"re-measure location {int(locations[k])}",
            }
        )
    return out


def validation_errors(
    x: NDArray[np.float64],
    q0: NDArray[np.float64],
    q1: NDArray[np.float64],
    hole_distance_mm: float,
    beta_deg: Sequence[float],
) -> dict[str, Any]:
    """Fig. 6's figures: mean, sd and max of |D − |p⁰ − p¹|| (mm), and parallelism (deg)."""
    dist, angle = hole_distance_errors(x, q0, q1, hole_distance_mm, beta_deg)
    return {
        "n": int(dist.size),
        "mean_mm": float(dist.mean()),
        "sd_mm": float(dist.std(ddof=1)) if dist.size > 1 else 0.0,
        "max_mm": float(dist.max()),
        "parallelism_mean_deg": float(angle.mean()),
        "parallelism_max_deg": float(angle.max()),
        "per_location_mm": dist.tolist(),
    }


__all__ = [
    "DEFAULT_NOISE",
    "METHODS",
    "PAPER_ITERATIONS",
    "PAPER_R",
    "Calibration",
    "Stage",
    "TermNoise",
    "calibrate_session",
    "find_outliers",
    "fit",
    "predicted_distance_sd",
    "run_lm",
    "run_spsa",
    "validation_errors",
]


@dataclass
class Calibration:
    """A solved session: the fit, the validation figures and the output model."""

    result: OptimizeResult
    model: KinematicModel
    training_locations: list[int]
    validation_locations: list[tuple[str, int]]
    validation_before: dict[str, Any] | None
    validation_after: dict[str, Any] | None
    outliers: list[dict[str, Any]]
    session_digest: str
    warnings: list[str]
    #: Articulation spread (the single-point articulation test's figures) on the
    #: held-out cone-seat places, nominal and calibrated, and on the training places.
    articulation_before: dict[str, Any] | None = None
    articulation_after: dict[str, Any] | None = None
    articulation_training: dict[str, Any] | None = None

    def summary(self) -> dict[str, Any]:
        """Everything a report or the file's provenance needs, JSON-ready."""
        r = self.result
        ident = r.identifiability
        return {
            "method": r.method,
            "paper": bool(r.paper),
            "success": bool(r.success),
            "message": r.message,
            "session_digest": self.session_digest,
            "stages": [s.as_dict() for s in r.stages],
            "training_locations": len(self.training_locations),
            "validation_locations": len(self.validation_locations),
            "free": list(r.free),
            "fixed": list(r.fixed),
            "unidentifiable": [
                {
                    "direction": d.name,
                    "held": p,
                    "reason": REASONS.get(p, "no effect on distances or parallelism"),
                }
                for d, p in zip(ident.unidentifiable, ident.to_fix, strict=True)
            ],
            "singular_at_solution": [
                {
                    "direction": d.name,
                    "relative_singular_value": d.relative_singular_value,
                    "reason": "numerically singular at the solution; the prior holds it",
                }
                for d in r.identifiability_at_solution.unidentifiable
            ],
            "weak": [
                {"direction": d.name, "relative_singular_value": d.relative_singular_value}
                for d in ident.weak
            ],
            "condition_number": ident.condition_number,
            "scale_relative_singular_value": r.scale_relative_singular_value,
            "noise": r.noise.as_dict(),
            "uncertainty": r.uncertainty,
            "predicted_distance_sd_mm": r.predicted_distance_sd_mm,
            "validation_before": _brief(self.validation_before),
            "validation_after": _brief(self.validation_after),
            "articulation_before": _brief(self.articulation_before),
            "articulation_after": _brief(self.articulation_after),
            "articulation_training": _brief(self.articulation_training),
            "tip_offset_along_stylus": self.tip_offset_note(),
            "held_by_construction": [
                {"parameter": p, "reason": HELD_REASONS[p]} for p in r.held_by_construction
            ],
            "joint_noise": r.joint_noise,
            "chi2": {**r.chi2_split, "degrees_of_freedom": r.dof},
            "outliers": self.outliers,
            "warnings": self.warnings,
        }

    def tip_offset_note(self) -> dict[str, Any]:
        """Whether hz (the tip along the stylus) was seen, in words and numbers."""
        r = self.result
        if "hz" in r.free:
            return {
                "identified": True,
                "uncertainty_mm": r.uncertainty.get("hz"),
                "message": f"hz is identified by the articulations at {r.articulation_places} "
                f"cone-seat places ({r.articulation_readings} articulations)",
            }
        return {
            "identified": False,
            "uncertainty_mm": None,
            "message": "hz held at nominal: " + HELD_REASONS["hz"]
            if "hz" in r.held_by_construction
            else "hz held at nominal",
        }


def _brief(v: dict[str, Any] | None) -> dict[str, Any] | None:
    if v is None:
        return None
    return {k: val for k, val in v.items() if k not in ("per_location_mm", "per_place_max_mm")}


def articulation_spread(
    x: NDArray[np.float64], readings: Mapping[int, ArrayLike], beta_deg: Sequence[float]
) -> dict[str, Any]:
    """The single-point articulation test's figures of the model ``x`` on these places.

    ``max_mm``: the largest tip deviation from its place's mean; ``two_sigma_mm``:
    2σ pooled over the places (as ``idcmmd verify``); per place the largest.
    """
    model = KinematicModel.from_vector(x, beta_deg=beta_deg)
    res = spat_test(model, readings)
    return {
        "places": len(res.places),
        "articulations": res.n,
        "max_mm": res.max_mm,
        "two_sigma_mm": res.two_sigma_mm,
        "per_place_max_mm": [p.max_mm for p in res.places],
    }


def calibrate_session(
    session: Session,
    nominal: KinematicModel,
    *,
    method: str = "spsa+lm",
    paper: bool = False,
    tuned: bool = False,
    iterations: int = PAPER_ITERATIONS,
    seed: int | None = 0,
    holdout: int = 0,
    validate: Session | None = None,
    fix: Sequence[str] = (),
    free_hole_distance: bool = False,
    hole_distance_mm: float | None = None,
    prior_weight: float = 1.0,
) -> Calibration:
    """Solve a session (see :func:`fit`), refusing what cannot be solved.

    Refuses (``ValueError``, naming the location or value): an incomplete
    location, fewer than 2 complete training locations, D outside the
    fixture bounds. ``holdout`` complete locations (drawn with ``seed``), the
    session's ``validation`` locations, the cone-seat places its header lists
    as ``meta.held_out_places`` and every complete location and place of
    ``validate`` are never trained on; they give the before/after figures.
    """
    incomplete = session.incomplete_locations()
    if incomplete:
        detail = ", ".join(
            f"location {loc} has only hole {next(h for (lc, h) in session.insertions if lc == loc)}"
            for loc in incomplete
        )
        raise ValueError(
            f"{session.path}: incomplete location(s): {detail}; "
            "re-measure the missing hole or undo it"
        )
    fixture = session.header.fixture
    d_cert = fixture.hole_distance_mm if hole_distance_mm is None else float(hole_distance_mm)
    lo, hi = fixture.bounds_mm
    if not lo <= d_cert <= hi:
        raise ValueError(
            f"{session.path}: hole distance D = {d_cert} mm lies outside the fixture bounds "
            f"[{lo}, {hi}] mm"
        )
    if int(holdout) != holdout or holdout < 0:
        raise ValueError(f"`holdout` must be a non-negative integer, got {holdout!r}")
    train = session.complete_locations(validation=False)
    gen = np.random.default_rng(seed)
    held: list[int] = []
    if holdout:
        if holdout > len(train) - 2:
            raise ValueError(
                f"`holdout` {holdout} leaves fewer than 2 of the {len(train)} complete "
                "locations for training"
            )
        held = sorted(int(v) for v in gen.choice(train, size=int(holdout), replace=False))
        train = [loc for loc in train if loc not in held]
    if len(train) < 2:
        raise ValueError(
            f"{session.path}: need at least 2 complete fixture locations to train on, "
            f"found {len(train)}"
        )
    warnings = list(session.warnings)
    x_nom = nominal.to_vector()
    x_nom[INDEX_D] = d_cert
    r0, r1 = session.repeat_pairs()
    noise = TermNoise.from_repeats(x_nom, r0, r1, nominal.beta_deg)
    if noise is None:
        noise = DEFAULT_NOISE
        warnings.append(
            "no repeat measurements in the session: using default noise figures "
            f"(distance {DEFAULT_NOISE.distance_mm} mm) for weights and SPSA's C"
        )
    q0, q1, locs = session.pairs(train)
    spat = _usable_places(session, warnings)
    # cone-seat places the session's plan held out (the guided flow's): never trained on
    own_held = {int(p) for p in session.header.meta.get("held_out_places", ())}
    own_held_places = {p: q for p, q in spat.items() if p in own_held}
    spat = {p: q for p, q in spat.items() if p not in own_held}
    result = fit(
        q0,
        q1,
        nominal,
        spat=spat,
        method=method,
        paper=paper,
        tuned=tuned,
        hole_distance_mm=d_cert,
        bounds_mm=(lo, hi),
        fix=fix,
        free_hole_distance=free_hole_distance,
        noise=noise,
        iterations=iterations,
        prior_weight=prior_weight,
        rng=gen,
    )
    outliers = find_outliers(result.normalised_residuals, [int(v) for v in locs])
    for o in outliers:
        warnings.append(
            f"location {o['location']} does not fit the others "
            f"({o['score']:.0f} sigma): {o['message']}"
        )
    # validation: never trained on
    vq0: list[NDArray[np.float64]] = []
    vq1: list[NDArray[np.float64]] = []
    vlocs: list[tuple[str, int]] = []
    own_val = sorted(set(held) | set(session.complete_locations(validation=True)))
    if own_val:
        a, b, ids = session.pairs(own_val)
        vq0.append(a)
        vq1.append(b)
        vlocs += [(session.path, int(i)) for i in ids]
    if validate is not None:
        bad = validate.incomplete_locations()
        if bad:
            warnings.append(f"{validate.path}: incomplete location(s) {bad} left out")
        a, b, ids = validate.pairs(validate.complete_locations())
        vq0.append(a)
        vq1.append(b)
        vlocs += [(validate.path, int(i)) for i in ids]
    before = after = None
    if vlocs:
        a, b = np.vstack(vq0), np.vstack(vq1)
        before = validation_errors(x_nom, a, b, d_cert, nominal.beta_deg)
        after = validation_errors(result.x, a, b, d_cert, nominal.beta_deg)
    held_places = dict(own_held_places)
    if validate is not None:  # numbered after the session's own, when it has some
        offset = max(held_places) + 1 if held_places else 0
        for p, q in _usable_places(validate, warnings).items():
            held_places[p + offset] = q
    art_before = art_after = art_train = None
    if held_places:
        art_before = articulation_spread(x_nom, held_places, nominal.beta_deg)
        art_after = articulation_spread(result.x, held_places, nominal.beta_deg)
    if spat:
        art_train = articulation_spread(result.x, spat, nominal.beta_deg)
    cal = Calibration(
        result=result,
        model=result.model,
        training_locations=[int(v) for v in locs],
        validation_locations=vlocs,
        validation_before=before,
        validation_after=after,
        outliers=outliers,
        session_digest=session.digest,
        warnings=warnings,
        articulation_before=art_before,
        articulation_after=art_after,
        articulation_training=art_train,
    )
    provenance = {
        "method": method if not paper else f"{method} (paper)",
        "settings": {
            "paper": paper,
            "tuned_spsa": tuned,
            "iterations": iterations,
            "seed": seed,
            "holdout": holdout,
            "fixed": list(result.fixed),
            "free_hole_distance": free_hole_distance,
            "prior_weight": prior_weight,
            "stages": [s.settings for s in result.stages],
        },
        "session": {"path": session.path, "digest": session.digest},
        "nominal_digest": nominal.digest(),
        "statistics": {
            k: v
            for k, v in cal.summary().items()
            if k
            in (
                "stages",
                "training_locations",
                "validation_locations",
                "validation_before",
                "validation_after",
                "articulation_before",
                "articulation_after",
                "articulation_training",
                "tip_offset_along_stylus",
                "held_by_construction",
                "joint_noise",
                "predicted_distance_sd_mm",
                "uncertainty",
                "noise",
                "outliers",
                "unidentifiable",
                "condition_number",
            )
        },
    }
    arm = nominal.arm or (dict(session.header.arm) if session.header.arm else None)
    # what the file keeps of its own error (idcmm.calibration.uncertainty)
    why = {
        n: HELD_REASONS.get(n, REASONS.get(n, "held at its nominal value")) for n in result.fixed
    }
    noise_model = noise_as_weighted(noise_from_session(session)[0], result.joint_noise)
    covariance = CalibrationCovariance(tuple(result.free), result.covariance, why, noise_model)
    model = KinematicModel.from_vector(
        result.x,
        beta_deg=nominal.beta_deg,
        arm=arm,
        provenance=_jsonable(provenance),
        covariance=covariance,
    )
    cal.model = model
    return cal


def _usable_places(session: Session, warnings: list[str]) -> dict[int, NDArray[np.float64]]:
    """The session's cone-seat places with at least 2 articulations; the others are named."""
    out = {}
    for place, (_, q) in session.spat_readings().items():
        if q.shape[0] >= 2:
            out[place] = q
        else:
            warnings.append(
                f"{session.path}: cone-seat place {place} has only {q.shape[0]} articulation; "
                "left out (a place needs at least 2)"
            )
    return out


def _jsonable(obj: Any) -> Any:
    """Plain JSON types only (numpy scalars and arrays converted, NaN to None)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj
