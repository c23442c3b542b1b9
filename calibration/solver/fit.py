"""Calibrate a model to paired insertions and articulations: the strategies and their result.

One :class:`Method` names the five strategies (the command line's
``--method``, ``--paper`` and ``--tuned-spsa`` map onto it at the boundary):

* ``SPSA_LM`` (default) — SPSA on the noise-weighted objective in whitened
  Gauss–Newton coordinates (:func:`.stages.run_spsa_whitened`; not the
  paper's gains), then least squares from its result. Stages reported apart.
* ``LM`` — least squares alone (:func:`.stages.run_lm`) on the residuals
  whitened by the physical noise model (:mod:`.noise`), with the analytic
  Jacobian and a weak prior toward the nominal: one extra residual per free
  unknown, ``(x − x_nominal) / σ_prior`` with ``σ_prior`` =
  :data:`~.identify.PARAMETER_SCALES` (1 mm, 1°, 0.01, ...) over
  ``prior_weight``. The fixture sees some directions only faintly (joints 2
  and 3 are nearly parallel); without the prior the faint ones amplify noise
  into unphysical values (on the paper preset: α1 off by 87° and d4 by
  650 mm, a model that fits the one-plate design but is 80–370× the noise
  floor on a second plate height; see the benchmark).
* ``SPSA`` — the whitened SPSA alone.
* ``PAPER`` — SPSA exactly as the paper ran it (Eqs. 13–16: R = 2e-6, C the
  noise's hole-distance standard deviation, B = 0.1 K, all 29 unknowns free,
  only D bounded), on Eq. 13 with :data:`~.cost.DEFAULT_WEIGHTS`.
* ``TUNED`` — SPSA on Eq. 13 divided by each term's noise, with per-unknown
  scaling, gain calibration and blocking (:func:`.stages.run_spsa`).

Unknowns the fixture cannot determine (:mod:`.identify`) are held at their
nominal values (except by ``PAPER``); ``fix`` holds more. D is the fixture's
certified distance and held unless ``free_hole_distance``. A :class:`FitResult`
holds the solution, each stage, what was held and why, the covariance and
the noise model the residuals were weighted with.
"""

from __future__ import annotations

import dataclasses
import enum
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import OptimizeResult

from idcmm.calibration.model import INDEX_D, N_PARAMETERS, PARAMETER_NAMES, KinematicModel
from idcmm.calibration.solver.articulation import ArticulationCost
from idcmm.calibration.solver.cost import FixtureCost
from idcmm.calibration.solver.estimate import UNMEASURED, weighted_problem
from idcmm.calibration.solver.identify import (
    NULL_TOL,
    NUMERIC_TOL,
    REASONS,
    Identifiability,
    analyse,
    covariance,
    perfect_fit_partner,
    scale_observability,
)
from idcmm.calibration.solver.noise import NoiseModel
from idcmm.calibration.solver.stages import (
    OBJECTIVE,
    PAPER_ITERATIONS,
    Stage,
    run_lm,
    run_spsa,
    run_spsa_whitened,
)
from idcmm.calibration.solver.weighted import Problem


class Method(enum.Enum):
    """The five calibration strategies (see the module docstring)."""

    SPSA_LM = "spsa+lm"
    LM = "lm"
    SPSA = "spsa"
    PAPER = "paper"
    TUNED = "tuned"

    @classmethod
    def parse(cls, value: Method | str) -> Method:
        """A member from itself or its value; ``ValueError`` naming the choices."""
        if isinstance(value, Method):
            return value
        try:
            return cls(value)
        except ValueError:
            choices = ", ".join(m.value for m in cls)
            raise ValueError(f"`method` must be one of {choices}, got {value!r}") from None

    @property
    def spsa_stage(self) -> str | None:
        """The SPSA stage's name in reports, or ``None`` when no SPSA runs."""
        names = {
            "spsa+lm": "spsa",
            "spsa": "spsa",
            "paper": "spsa (paper)",
            "tuned": "spsa (tuned)",
        }
        return names.get(self.value)

    @property
    def polishes(self) -> bool:
        """Whether least squares runs (alone or after SPSA)."""
        return self in (Method.SPSA_LM, Method.LM)


@dataclass(frozen=True)
class FitOptions:
    """How to fit: the strategy and what it may change. ``method`` may be given by value."""

    method: Method = Method.SPSA_LM
    iterations: int = PAPER_ITERATIONS
    fix: tuple[str, ...] = ()
    free_hole_distance: bool = False
    prior_weight: float = 1.0
    #: The paper SPSA's C (default: the noise model's hole-distance standard deviation).
    spsa_C: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "method", Method.parse(self.method))
        object.__setattr__(self, "fix", tuple(self.fix))
        if int(self.iterations) != self.iterations or self.iterations < 1:
            raise ValueError(f"`iterations` must be a positive integer, got {self.iterations!r}")
        if not self.prior_weight >= 0:
            raise ValueError(f"`prior_weight` must be non-negative, got {self.prior_weight!r}")
        unknown = [f for f in self.fix if f not in PARAMETER_NAMES]
        if unknown:
            raise ValueError(
                f"`fix`: unknown parameter name(s) {', '.join(unknown)}; "
                f"expected names from {', '.join(PARAMETER_NAMES)}"
            )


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


@dataclass(frozen=True)
class Chi2:
    """The objective at the solution: data χ² by kind, the prior, and the data's dof."""

    holes: float
    articulations: float
    prior: float
    dof: int

    @property
    def data(self) -> float:
        return self.holes + self.articulations

    def to_json(self) -> dict[str, float]:
        return {
            "holes": self.holes,
            "articulations": self.articulations,
            "prior": self.prior,
            "degrees_of_freedom": self.dof,
        }


@dataclass(frozen=True)
class FitResult:
    """A fit: the solution, its stages, what was held and why, its covariance and noise.

    ``covariance`` is that of the ``free`` parameters (file units: mm, degrees,
    1), place points marginalised; ``uncertainty`` their standard deviations.
    ``identifiability`` is the analysis at the nominal (what was held),
    ``identifiability_at_solution`` what is numerically singular there (not
    held: the prior keeps it). ``success`` is true when every stage converged
    (SPSA: ran its iterations; least squares: met its tolerance).
    """

    x: NDArray[np.float64]
    model: KinematicModel
    method: Method
    stages: tuple[Stage, ...]
    free: tuple[str, ...]
    held_by_construction: tuple[str, ...]
    identifiability: Identifiability
    identifiability_at_solution: Identifiability
    covariance: NDArray[np.float64]
    uncertainty: dict[str, float]
    predicted_distance_sd_mm: float
    noise: NoiseModel
    chi2: Chi2
    #: Every parameter neither held by construction nor fixed by the caller (free ones
    #: and those the analysis held), and their covariance with the prior on all of them:
    #: what a prediction must count, the held and weak directions included.
    candidates: tuple[str, ...] = ()
    candidate_covariance: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0)))
    articulation_places: int = 0
    articulation_readings: int = 0
    scale_relative_singular_value: float | None = None

    def predicted_distance_sd(self, q0: ArrayLike, q1: ArrayLike) -> float:
        """RMS over these hole pairs of the hole-distance standard uncertainty the fit implies.

        Propagates :attr:`candidate_covariance`: a direction the data never saw
        keeps its prior's uncertainty (1 mm, 1°, ...) instead of none, so a
        design that identifies little predicts much. The certified D is what
        measurements are compared to, so its own part is left out.
        """
        names = list(self.candidates)
        if not names:
            return 0.0
        cost = FixtureCost.build(q0, q1, weights=(1, 0, 0, 0, 0), beta_deg=self.model.beta_deg)
        _, j = cost.residuals_and_jacobian(self.x)
        g = j[0::5][:, [PARAMETER_NAMES.index(n) for n in names]]
        if "D" in names:
            g[:, names.index("D")] = 0.0
        var = np.einsum("mi,ij,mj->m", g, self.candidate_covariance, g)
        return float(np.sqrt(np.mean(np.maximum(var, 0.0))))

    @property
    def fixed(self) -> list[str]:
        return [n for n in PARAMETER_NAMES if n not in self.free]

    @property
    def success(self) -> bool:
        return all(s.success for s in self.stages)

    @property
    def message(self) -> str:
        return "; ".join(f"{s.method}: {s.message}" for s in self.stages)

    @property
    def fun(self) -> float:
        return self.stages[-1].cost_after

    @property
    def nit(self) -> int:
        return sum(s.nit for s in self.stages)

    @property
    def nfev(self) -> int:
        return sum(s.nfev for s in self.stages)

    @property
    def joint_noise(self) -> dict[str, Any]:
        """Each joint's combined standard deviation (deg) and where its repeatability came from."""
        return {
            "joint_deg": self.noise.joint_sd_deg().tolist(),
            "source": self.noise.repeatability_source,
        }


@dataclass(frozen=True)
class FitData:
    """What a fit is given: the hole pairs' readings and the articulations', as costs."""

    holes: FixtureCost
    arts: ArticulationCost | None

    @classmethod
    def build(
        cls,
        q0: ArrayLike,
        q1: ArrayLike,
        spat: Mapping[int, ArrayLike] | None,
        beta_deg: Sequence[float],
    ) -> FitData:
        holes = FixtureCost.build(q0, q1, beta_deg=beta_deg)
        if holes.n_locations < 2:
            raise ValueError(
                f"`q0`/`q1`: need at least 2 complete fixture locations, got {holes.n_locations}"
            )
        arts = ArticulationCost.build(spat, beta_deg=beta_deg) if spat else None
        return cls(holes, arts)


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
    FitOptions(fix=tuple(fix))  # names checked once, in one place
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


def fit(
    q0: ArrayLike,
    q1: ArrayLike,
    nominal: KinematicModel,
    *,
    spat: Mapping[int, ArrayLike] | None = None,
    options: FitOptions | None = None,
    noise: NoiseModel | None = None,
    hole_distance_mm: float | None = None,
    bounds_mm: tuple[float, float] | None = None,
    rng: np.random.Generator | int | None = None,
) -> FitResult:
    """Calibrate ``nominal`` to the paired readings ``q0``, ``q1`` (M, 5) and articulations.

    ``spat`` holds articulation readings (n, 5) per cone-seat place: every
    articulation of a place puts the tip at one unknown point.
    ``hole_distance_mm`` is the fixture's certified D (default: the
    nominal's); ``bounds_mm`` bound D when it is estimated. ``noise`` is the
    physical noise model (default: a 3DX's encoders, the repeatability
    estimated from the residuals of a first fit).
    """
    opts = options or FitOptions()
    if not isinstance(nominal, KinematicModel):
        raise ValueError("`nominal` must be a KinematicModel")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    x_nom = nominal.to_vector()
    if hole_distance_mm is not None:
        x_nom[INDEX_D] = float(hole_distance_mm)
    if bounds_mm is not None and not bounds_mm[0] <= x_nom[INDEX_D] <= bounds_mm[1]:
        raise ValueError(
            f"`hole_distance_mm` {x_nom[INDEX_D]} lies outside the fixture bounds "
            f"[{bounds_mm[0]}, {bounds_mm[1]}] mm"
        )
    data = FitData.build(q0, q1, spat, nominal.beta_deg)
    free, ident, by_construction = choose_free(
        data.holes, x_nom, fix=opts.fix, free_hole_distance=opts.free_hole_distance, arts=data.arts
    )
    lm_free = sorted({*free, *([INDEX_D] if opts.free_hole_distance else [])})
    problem, noise = weighted_problem(
        data.holes, data.arts, x_nom, lm_free, noise or UNMEASURED, opts.prior_weight
    )
    d_bounds = bounds_mm if opts.free_hole_distance else None
    stages, x = _run_stages(opts, data, problem, x_nom, bounds_mm, d_bounds, gen)
    final_free = list(range(N_PARAMETERS)) if opts.method is Method.PAPER else lm_free
    return _result(
        opts, data, problem, noise, x, stages, final_free, ident, by_construction, nominal
    )


def _run_stages(
    opts: FitOptions,
    data: FitData,
    problem: Problem,
    x_nom: NDArray[np.float64],
    bounds_mm: tuple[float, float] | None,
    d_bounds: tuple[float, float] | None,
    gen: np.random.Generator,
) -> tuple[list[Stage], NDArray[np.float64]]:
    """Run the strategy's stages from the nominal; each stage starts where the last ended."""
    stages: list[Stage] = []
    x = x_nom.copy()
    if opts.method.spsa_stage is not None:
        t0 = time.perf_counter()
        if opts.method in (Method.PAPER, Method.TUNED):
            res, before, after, objective = _eq13_spsa(opts, data, problem, x, bounds_mm, gen)
        else:
            res = run_spsa_whitened(problem, x, iterations=opts.iterations, rng=gen)
            before, after, objective = problem.cost(x), res.fun, OBJECTIVE
        stages.append(_stage(opts.method.spsa_stage, before, after, res, t0, objective))
        x = res.x
    if opts.method.polishes:
        t0 = time.perf_counter()
        res = run_lm(problem, x, d_bounds=d_bounds)
        stages.append(_stage("lm", problem.cost(x), res.fun, res, t0, OBJECTIVE))
        x = res.x
    return stages, x


def _stage(
    name: str, before: float, after: float, res: OptimizeResult, t0: float, objective: str
) -> Stage:
    return Stage(
        name,
        before,
        after,
        int(res.nit),
        int(res.nfev),
        time.perf_counter() - t0,
        bool(res.success),
        str(res.message),
        [float(v) for v in res.get("history", [])],
        {**res.settings, "objective": objective},
    )


def _eq13_spsa(
    opts: FitOptions,
    data: FitData,
    problem: Problem,
    x: NDArray[np.float64],
    bounds_mm: tuple[float, float] | None,
    gen: np.random.Generator,
) -> tuple[OptimizeResult, float, float, str]:
    """The paper's SPSA (all 29 free) or the tuned one, on Eq. 13: result, costs, objective."""
    paper = opts.method is Method.PAPER
    spsa_free = list(range(N_PARAMETERS)) if paper else [int(i) for i in problem.free]
    bounds: list[tuple[float | None, float | None]] | None = None
    if INDEX_D in spsa_free and bounds_mm is not None:
        bounds = [(None, None)] * len(spsa_free)
        bounds[spsa_free.index(INDEX_D)] = (bounds_mm[0], bounds_mm[1])
    sigmas = term_sigmas(problem.noise, data.holes, problem.x_nominal)
    c_value = float(opts.spsa_C) if opts.spsa_C is not None else float(sigmas[0])
    weights = None if paper else 1.0 / sigmas**2
    res = run_spsa(
        data.holes,
        x,
        spsa_free,
        C=c_value,
        iterations=opts.iterations,
        bounds=bounds,
        term_weights=weights,
        rng=gen,
    )
    res.settings["free"] = [PARAMETER_NAMES[i] for i in spsa_free]
    own = data.holes if weights is None else data.holes.with_weights(weights)
    objective = "Eq. 13, the paper's weights" if paper else "Eq. 13 / noise"
    return res, own(x), own(res.x), objective


def term_sigmas(
    noise: NoiseModel, holes: FixtureCost, x: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Each of Eq. 12's five terms' standard deviation, RMS over the locations at ``x``.

    The distance's in mm, the cross product's per component; the dot term is
    second order in the misalignment and gets ``cross² / 2`` so that it never
    dominates.
    """
    unit = holes.with_weights(np.ones(5))
    cov = noise.hole_covariance(unit.reading_jacobian(x))
    var = np.mean(np.diagonal(cov, axis1=1, axis2=2), axis=0)
    cross = float(np.sqrt(np.sum(var[2:]) / 2.0))
    return np.array([np.sqrt(var[0]), cross**2 / 2.0, cross, cross, cross])


def _covariance_at(
    problem: Problem, x: NDArray[np.float64], variance: float
) -> NDArray[np.float64]:
    """Covariance of ``x[free]`` (file units) from the Jacobian at ``x``, points marginalised."""
    _, j = problem.residuals_and_jacobian(problem.theta_of(x))
    n = problem.n_free
    cov = covariance(j, variance)[:n, :n]
    return cov * np.outer(problem.scales, problem.scales)


def _result(
    opts: FitOptions,
    data: FitData,
    problem: Problem,
    noise: NoiseModel,
    x: NDArray[np.float64],
    stages: list[Stage],
    final_free: Sequence[int],
    ident: Identifiability,
    by_construction: Sequence[str],
    nominal: KinematicModel,
) -> FitResult:
    """The result of a fit that ended at ``x``: covariances, predictions, checks at the solution."""
    h, a, prior = problem.split(x)
    variance = (h + a) / problem.dof
    idx = np.asarray(sorted(final_free), dtype=np.int64)
    own = problem if list(idx) == list(problem.free) else _with_free(problem, idx)
    cov = _covariance_at(own, x, variance)
    held = set(opts.fix) | set(by_construction)
    cand = np.array([i for i in range(N_PARAMETERS) if PARAMETER_NAMES[i] not in held], np.int64)
    if opts.free_hole_distance:
        cand = np.union1d(cand, [INDEX_D]).astype(np.int64)
    cand_cov = _covariance_at(_with_free(problem, cand), x, variance)
    names = [PARAMETER_NAMES[i] for i in idx]
    # Near-parallel axes (joints 2 and 3) can be far more parallel on the real arm
    # than on the nominal one: look again at the solution and name what is
    # numerically singular there. Not held: the prior already keeps it in place,
    # and holding it at nominal would bias the directions it couples to.
    normed = data.holes.with_weights(1.0 / term_sigmas(noise, data.holes, problem.x_nominal) ** 2)
    at_solution = identifiability(normed, x, list(idx), null_tol=NUMERIC_TOL, arts=data.arts)
    scale_sv = None
    if opts.free_hole_distance:
        _, jac_after = normed.residuals_and_jacobian(x, structural=True)
        scale_sv = scale_observability(jac_after, x, sorted({*problem.free.tolist(), INDEX_D}))
    result = FitResult(
        x=x,
        model=KinematicModel.from_vector(x, beta_deg=nominal.beta_deg, arm=nominal.arm),
        method=opts.method,
        stages=tuple(stages),
        free=tuple(names),
        held_by_construction=tuple(by_construction),
        identifiability=ident,
        identifiability_at_solution=at_solution,
        covariance=cov,
        uncertainty={n: float(np.sqrt(cov[k, k])) for k, n in enumerate(names)},
        predicted_distance_sd_mm=0.0,
        noise=noise,
        chi2=Chi2(h, a, prior, problem.dof),
        candidates=tuple(PARAMETER_NAMES[i] for i in cand),
        candidate_covariance=cand_cov,
        articulation_places=data.arts.n_places if data.arts is not None else 0,
        articulation_readings=data.arts.n_readings if data.arts is not None else 0,
        scale_relative_singular_value=scale_sv,
    )
    predicted = result.predicted_distance_sd(data.holes.q0, data.holes.q1)
    return dataclasses.replace(result, predicted_distance_sd_mm=predicted)


def _with_free(problem: Problem, free: NDArray[np.int64]) -> Problem:
    """The same weighted data with other free unknowns (weights kept, prior on each)."""
    return dataclasses.replace(problem, free=np.asarray(free, dtype=np.int64))
