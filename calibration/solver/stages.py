"""The optimisers a fit runs, one stage each: least squares, whitened SPSA, the paper's SPSA.

Each returns a :class:`scipy.optimize.OptimizeResult` (``x`` the 29-vector,
``fun``, ``nit``, ``nfev``, ``status``, ``success``, ``message`` and
``settings``), as ``least_squares`` does, so a fit never branches on which
optimiser ran; :class:`Stage` is what a report keeps of each.

* :func:`run_lm` — ``scipy.optimize.least_squares`` on the whitened residuals
  of a :class:`.weighted.Problem` (holes, articulations and the weak prior),
  with the analytic Jacobian; its result carries the covariance.
* :func:`run_spsa_whitened` — the paper's SPSA recursion (Eqs. 6–10, 15) on
  the same objective, in coordinates where the Gauss–Newton curvature is the
  identity, with :data:`WHITENED_SPSA_GAINS`; keeps its best point.
* :func:`run_spsa` — SPSA on Eq. 13 itself: the paper's gains (R = 2e-6,
  C = the noise's hole-distance standard deviation) or, ``tuned``, Spall's
  per-unknown scaling, gain calibration and blocking on Eq. 13 divided by
  each term's noise (gradient averaging measured worse per evaluation here,
  so it stays at 1).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import OptimizeResult, least_squares

from idcmm.calibration.model import INDEX_D
from idcmm.calibration.solver.cost import FixtureCost
from idcmm.calibration.solver.identify import PARAMETER_SCALES, covariance
from idcmm.calibration.solver.spsa import ALPHA, minimize_spsa
from idcmm.calibration.solver.weighted import Problem

#: The paper's SPSA gains (Section 4): R after trial runs, K iterations.
PAPER_R = 2e-6
PAPER_ITERATIONS = 700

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

#: What the default stages minimise (their cost_before / cost_after), for reports.
OBJECTIVE = "chi-squared of the noise-weighted residuals plus the prior"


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


def _embed(x_base: NDArray[np.float64], free: Sequence[int], ys: NDArray[np.float64]) -> Any:
    out = np.repeat(x_base[None, :], ys.shape[0], axis=0)
    out[:, free] = ys
    return out


def run_spsa(
    cost: FixtureCost,
    x_start: NDArray[np.float64],
    free: Sequence[int],
    *,
    C: float,
    iterations: int = PAPER_ITERATIONS,
    bounds: Sequence[tuple[float | None, float | None]] | None = None,
    term_weights: NDArray[np.float64] | None = None,
    rng: np.random.Generator | None = None,
) -> OptimizeResult:
    """SPSA on Eq. 13 over the unknowns ``free`` of the 29, others held at ``x_start``.

    The paper's gains (R = :data:`PAPER_R`, the given C) by default. With
    ``term_weights`` (1/σ² of each of the five terms) it runs tuned instead:
    per-unknown scaling (in units of :data:`PARAMETER_SCALES`), gain
    calibration (first step 0.05 of those units) and blocking, on Eq. 13
    weighted by those.
    """
    idx = list(free)
    objective = cost
    options: dict[str, Any] = {"R": PAPER_R, "C": C}
    if term_weights is not None:
        objective = cost.with_weights(term_weights)
        options = {"C": 0.01, "scale": PARAMETER_SCALES[idx], "gain_step": 0.05, "blocking": True}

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
    res.settings["tuned"] = term_weights is not None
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
            "joint_noise_deg": problem.noise.joint_sd_deg().tolist(),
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
    res = minimize_spsa(
        many,
        np.zeros(problem.n_free),
        iterations=iterations,
        rng=rng,
        vectorized=True,
        bounds=[(-WHITENED_SPSA_BOX * v_, WHITENED_SPSA_BOX * v_) for v_ in s],
        evaluate_iterates=False,
        R=first * (opts["B"] + 1.0) ** ALPHA,
        C=opts["C"],
        B=opts["B"],
    )
    x = problem.x_of(y0 + (res.x_best / s) @ v.T)
    res.x = x
    res.fun = problem.cost(x)
    res.settings.update({"coordinates": "whitened Gauss-Newton at the start", "kept": "best"})
    return res
