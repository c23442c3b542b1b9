"""The joint repeatability no repeat measured: estimated from a fit's residuals.

A session without repeat records knows its encoders' resolution (the counts
per revolution) and the seating scatter (a documented default), but not how
repeatably the joints read. What the resolution and the seating leave of the
residuals, once the gross errors are out (:mod:`.robust`), is given to the
joints: one repeatability for every joint that makes the data's χ² its
degrees of freedom (:func:`repeatability_from_residuals`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from idcmm.calibration.solver.articulation import ArticulationCost
from idcmm.calibration.solver.cost import FixtureCost
from idcmm.calibration.solver.noise import THREEDX_COUNTS_PER_REV, NoiseModel
from idcmm.calibration.solver.stages import run_lm
from idcmm.calibration.solver.weighted import Problem

#: A session with no measured repeatability: the 3DX's encoders and nothing more.
UNMEASURED = NoiseModel.from_counts(THREEDX_COUNTS_PER_REV)


def repeatability_from_residuals(
    problem: Problem, x: NDArray[np.float64]
) -> tuple[NoiseModel, Problem]:
    """One repeatability (deg, every joint) that makes the data's χ² at ``x`` its dof.

    For data with no repeats, once gross errors are out: the resolution and
    the seating are known, so only what they leave unexplained is given to
    the joints. 0 when they already explain it all (the χ² is then below its
    dof, which :func:`.robust.consistency` judges).
    """
    base = problem.noise
    at = problem.x_nominal

    def chi2(r: float) -> tuple[float, Problem]:
        trial = problem.with_noise(base.with_repeatability((r,) * 5, source=""), weights_at=at)
        h, a, _ = trial.split(x)
        return h + a, trial

    lo, hi = 0.0, max(float(np.max(base.resolution_deg)), 1e-4)
    if chi2(lo)[0] <= problem.dof:
        hi = 0.0
    else:
        while chi2(hi)[0] > problem.dof and hi < 10.0:
            lo, hi = hi, 2.0 * hi
        for _ in range(40):  # χ² falls as r grows: bisect to 1e-12 of the bracket
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if chi2(mid)[0] > problem.dof else (lo, mid)
    source = f"estimated from the residuals ({problem.dof} degrees of freedom; no repeats)"
    noise = base.with_repeatability((hi,) * 5, source=source)
    return noise, problem.with_noise(noise, weights_at=at)


#: Where the estimate of an unmeasured repeatability starts (deg, every joint): the
#: paper preset's reading noise. A first fit needs some weight on every term.
FIRST_GUESS_DEG = 0.004


def needs_estimate(noise: NoiseModel) -> bool:
    """Whether nothing has measured or estimated this model's repeatability yet."""
    return not (noise.repeatability_measured or noise.repeatability_source.startswith("estimated"))


def first_guess(noise: NoiseModel) -> NoiseModel:
    """The model with :data:`FIRST_GUESS_DEG` as its repeatability, to start an estimate."""
    return noise.with_repeatability((FIRST_GUESS_DEG,) * 5, source="first guess")


def weighted_problem(
    holes: FixtureCost,
    arts: ArticulationCost | None,
    x_nominal: NDArray[np.float64],
    free: Sequence[int],
    noise: NoiseModel,
    prior_weight: float,
) -> tuple[Problem, NoiseModel]:
    """The weighted problem; an unmeasured repeatability estimated from a first fit's residuals."""
    estimate = needs_estimate(noise)
    problem = Problem.build(
        holes,
        arts,
        x_nominal,
        x_nominal,
        free,
        first_guess(noise) if estimate else noise,
        prior_weight=prior_weight,
    )
    if not estimate:
        return problem, noise
    x = x_nominal
    for _ in range(2):  # the weights move the fit a little, the fit the estimate
        x = run_lm(problem, x).x
        noise, problem = repeatability_from_residuals(problem, x)
    return problem, noise
