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
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import OptimizeResult, least_squares

from .cost import FixtureCost, hole_distance_errors
from .identify import (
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
from .model import INDEX_D, N_PARAMETERS, PARAMETER_NAMES, KinematicModel
from .session import Session
from .spsa import minimize_spsa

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
        g = cost.reading_jacobian(x) * np.tile(np.asarray(self.joint_deg), 2)
        w, v = np.linalg.eigh(g @ np.transpose(g, (0, 2, 1)))
        keep = w > w[:, -1:] * 1e-8
        inv_sqrt = np.where(keep, 1.0 / np.sqrt(np.where(keep, w, 1.0)), 0.0)
        return np.transpose(v, (0, 2, 1)) * inv_sqrt[:, :, None]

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


def choose_free(
    cost: FixtureCost,
    x_nominal: NDArray[np.float64],
    *,
    fix: Sequence[str] = (),
    free_hole_distance: bool = False,
) -> tuple[list[int], Identifiability]:
    """The unknowns to estimate: all but the unidentifiable ones, D and ``fix``."""
    unknown = [f for f in fix if f not in PARAMETER_NAMES]
    if unknown:
        raise ValueError(
            f"`fix`: unknown parameter name(s) {', '.join(unknown)}; "
            f"expected names from {', '.join(PARAMETER_NAMES)}"
        )
    held = set(fix)
    if not free_hole_distance:
        held.add("D")
    candidates = [i for i, n in enumerate(PARAMETER_NAMES) if n not in held]
    ident = identifiability(cost, x_nominal, candidates)
    free = [i for i in candidates if PARAMETER_NAMES[i] not in ident.to_fix]
    return free, ident


def identifiability(
    cost: FixtureCost,
    x: NDArray[np.float64],
    candidates: Sequence[int],
    *,
    null_tol: float = NULL_TOL,
) -> Identifiability:
    """SVD analysis of the structural Jacobian at ``x``, on readings ``x`` fits perfectly.

    See :func:`.identify.perfect_fit_partner`: the session's placements, the
    misfit removed, so that invariances are exact nulls and not noise-sized.
    """
    q1 = perfect_fit_partner(x, cost.q0, cost.q1, cost.beta_deg)
    ideal = FixtureCost.build(cost.q0, q1, weights=cost.weights, beta_deg=cost.beta_deg)
    _, jac = ideal.residuals_and_jacobian(x, structural=True)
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
    cost: FixtureCost,
    x_start: NDArray[np.float64],
    x_nominal: NDArray[np.float64],
    free: Sequence[int],
    noise: TermNoise,
    *,
    prior_weight: float = 1.0,
    d_bounds: tuple[float, float] | None = None,
    max_nfev: int = 200,
) -> OptimizeResult:
    """Least squares on noise-whitened residuals and the weak prior (see the module doc).

    Each location's five terms are multiplied by :meth:`TermNoise.whitening`,
    taken at the start and once more at the first solution (the noise's reach
    depends on the geometry a little), so the data part is a χ² in the
    measured noise. Works in scaled unknowns
    ``y = (x − x_nominal) / PARAMETER_SCALES``; the result carries ``x`` (29),
    the data χ², the covariance of ``x[free]`` and ``residual_variance``
    (χ² per degree of freedom).
    """
    first = _lm_pass(cost, x_start, x_nominal, free, noise, prior_weight, d_bounds, max_nfev)
    if noise.joint_deg is None:
        return first
    second = _lm_pass(cost, first.x, x_nominal, free, noise, prior_weight, d_bounds, max_nfev)
    second.nfev += first.nfev
    second.nit += first.nit
    return second


def _lm_pass(
    cost: FixtureCost,
    x_start: NDArray[np.float64],
    x_nominal: NDArray[np.float64],
    free: Sequence[int],
    noise: TermNoise,
    prior_weight: float,
    d_bounds: tuple[float, float] | None,
    max_nfev: int,
) -> OptimizeResult:
    idx = np.array(free, dtype=np.int64)
    sc = PARAMETER_SCALES[idx]
    unit = cost.with_weights(np.ones(5))
    white = noise.whitening(unit, x_start)
    base = x_nominal.copy()
    base[np.setdiff1d(np.arange(N_PARAMETERS), idx)] = x_start[
        np.setdiff1d(np.arange(N_PARAMETERS), idx)
    ]
    cache: dict[bytes, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}

    def unpack(y: NDArray[np.float64]) -> NDArray[np.float64]:
        x = base.copy()
        x[idx] = x_nominal[idx] + y * sc
        return x

    def evaluate(y: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        key = y.tobytes()
        if key not in cache:
            cache.clear()
            r, j = unit.residuals_and_jacobian(unpack(y))
            m = unit.n_locations
            rw = np.einsum("mij,mj->mi", white, r.reshape(m, 5)).ravel()
            jw = np.einsum("mij,mjk->mik", white, j.reshape(m, 5, -1)[:, :, idx] * sc)
            cache[key] = (rw, jw.reshape(m * 5, idx.size))
        return cache[key]

    n = idx.size

    def fun(y: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.concatenate((evaluate(y)[0], prior_weight * y))

    def jac(y: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.vstack((evaluate(y)[1], prior_weight * np.eye(n)))

    y0 = (x_start[idx] - x_nominal[idx]) / sc
    kwargs: dict[str, Any] = {"method": "lm"}
    d_pos = np.flatnonzero(idx == INDEX_D)
    if d_bounds is not None and d_pos.size:
        lo = np.full(n, -np.inf)
        hi = np.full(n, np.inf)
        k = int(d_pos[0])
        lo[k] = (d_bounds[0] - x_nominal[INDEX_D]) / sc[k]
        hi[k] = (d_bounds[1] - x_nominal[INDEX_D]) / sc[k]
        y0[k] = np.clip(y0[k], lo[k], hi[k])
        kwargs = {"method": "trf", "bounds": (lo, hi)}
    res = least_squares(
        fun, y0, jac=jac, xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=max_nfev, **kwargs
    )
    r_data, j_data = evaluate(res.x)
    m = int(np.count_nonzero(np.any(white != 0.0, axis=2)))  # whitened rows that carry data
    chi2 = float(r_data @ r_data)
    dof = max(m - n, 1)
    variance = chi2 / dof
    cov_y = covariance(np.vstack((j_data, prior_weight * np.eye(n))), variance)
    out = OptimizeResult(
        x=unpack(res.x),
        fun=chi2,
        nit=int(res.nfev),
        nfev=int(res.nfev),
        njev=int(res.njev or 0),
        status=int(res.status),
        success=bool(res.success),
        message=str(res.message),
        residual_variance=variance,
        covariance=cov_y * np.outer(sc, sc),
        free=idx,
        settings={"method": "lm", "prior_weight": prior_weight, "noise": noise.as_dict()},
    )
    return out


def fit(
    q0: ArrayLike,
    q1: ArrayLike,
    nominal: KinematicModel,
    *,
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
    """Calibrate ``nominal`` to the paired readings ``q0``, ``q1`` (M, 5).

    ``hole_distance_mm`` is the fixture's certified D (default: the
    nominal's); ``bounds_mm`` bound D when it is estimated. ``spsa_C`` is
    SPSA's C (default: the noise's distance standard deviation). Returns an
    ``OptimizeResult`` with ``x`` (29), ``model``, ``stages`` (one
    :class:`Stage` per optimiser), ``free``/``fixed`` (names),
    ``identifiability`` (at the nominal), ``identifiability_at_solution``
    (numerically singular directions there), ``uncertainty`` (standard
    uncertainty per free unknown), ``predicted_distance_sd_mm`` and
    ``normalised_residuals`` (M, 5).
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
    noise = noise or DEFAULT_NOISE
    c_value = float(spsa_C) if spsa_C is not None else noise.distance_mm
    free, ident = choose_free(cost, x_nom, fix=fix, free_hole_distance=free_hole_distance)
    d_bounds = bounds_mm if free_hole_distance else None
    stages: list[Stage] = []
    x = x_nom.copy()
    spsa_res: OptimizeResult | None = None
    if method in ("spsa", "spsa+lm"):
        spsa_free = list(range(N_PARAMETERS)) if paper else free
        bounds = None
        d_free = INDEX_D in spsa_free
        if d_free and bounds_mm is not None:
            bounds = [(None, None)] * len(spsa_free)
            bounds[spsa_free.index(INDEX_D)] = (bounds_mm[0], bounds_mm[1])
        t0 = time.perf_counter()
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
        wall = time.perf_counter() - t0
        name = "spsa (paper)" if paper else "spsa (tuned)" if tuned else "spsa"
        spsa_res.settings["free"] = [PARAMETER_NAMES[i] for i in spsa_free]
        stages.append(
            Stage(
                name,
                cost(x),
                cost(spsa_res.x),
                spsa_res.nit,
                spsa_res.nfev,
                wall,
                spsa_res.success,
                spsa_res.message,
                [float(v) for v in spsa_res.history],
                spsa_res.settings,
            )
        )
        x = spsa_res.x
    lm_res: OptimizeResult | None = None
    if method in ("lm", "spsa+lm"):
        t0 = time.perf_counter()
        lm_free = free + ([INDEX_D] if free_hole_distance and INDEX_D not in free else [])
        lm_res = run_lm(
            cost, x, x_nom, sorted(lm_free), noise, prior_weight=prior_weight, d_bounds=d_bounds
        )
        wall = time.perf_counter() - t0
        stages.append(
            Stage(
                "lm",
                cost(x),
                cost(lm_res.x),
                lm_res.nit,
                lm_res.nfev,
                wall,
                lm_res.success,
                lm_res.message,
                [],
                lm_res.settings,
            )
        )
        x = lm_res.x
    if paper and lm_res is None:
        final_free = list(PARAMETER_NAMES)
    elif lm_res is not None:
        final_free = [PARAMETER_NAMES[i] for i in lm_res.free]
    else:
        final_free = [PARAMETER_NAMES[i] for i in free]
    uncertainty: dict[str, float] = {}
    predicted = float("nan")
    normed = cost.with_weights(noise.weights())
    if lm_res is not None:
        cov = lm_res.covariance
        idx = lm_res.free
        uncertainty = {PARAMETER_NAMES[i]: float(np.sqrt(cov[k, k])) for k, i in enumerate(idx)}
        predicted = predicted_distance_sd(cost, x, idx, cov)
    else:
        # SPSA gives no curvature; take it from the Jacobian at its result
        idx = np.array([i for i in range(N_PARAMETERS) if PARAMETER_NAMES[i] in final_free])
        r, j = normed.residuals_and_jacobian(x)
        jj = j[:, idx] * PARAMETER_SCALES[idx]
        n = idx.size
        variance = float(r @ r) / max(r.size - n, 1)
        cov_y = covariance(np.vstack((jj, prior_weight * np.eye(n))), variance)
        cov = cov_y * np.outer(PARAMETER_SCALES[idx], PARAMETER_SCALES[idx])
        uncertainty = {PARAMETER_NAMES[i]: float(np.sqrt(cov[k, k])) for k, i in enumerate(idx)}
        predicted = predicted_distance_sd(cost, x, idx, cov)
    # Near-parallel axes (joints 2 and 3) can be far more parallel on the real arm
    # than on the nominal one: look again at the solution and name what is
    # numerically singular there. Not held: the prior already keeps it in place,
    # and holding it at nominal would bias the directions it couples to.
    at_solution = identifiability(normed, x, list(idx), null_tol=NUMERIC_TOL)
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
        identifiability=ident,
        identifiability_at_solution=at_solution,
        scale_relative_singular_value=scale_sv,
        uncertainty=uncertainty,
        predicted_distance_sd_mm=predicted,
        noise=noise,
        normalised_residuals=normed.terms(x) / noise.sigmas(),
    )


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
            "outliers": self.outliers,
            "warnings": self.warnings,
        }


def _brief(v: dict[str, Any] | None) -> dict[str, Any] | None:
    if v is None:
        return None
    return {k: val for k, val in v.items() if k != "per_location_mm"}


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
    session's ``validation`` locations and every complete location of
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
    result = fit(
        q0,
        q1,
        nominal,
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
    model = KinematicModel.from_vector(
        result.x, beta_deg=nominal.beta_deg, arm=arm, provenance=_jsonable(provenance)
    )
    cal.model = model
    return cal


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
