"""Simultaneous perturbation stochastic approximation (SPSA), usable on its own.

The paper's Eqs. 6–10, 15 and 16, exactly: at iteration k = 1…K every
unknown is perturbed at once by ``±C_k`` (a fresh Bernoulli ±1 vector Δ each
iteration), the two costs give the gradient estimate
``g_q = (F(x + C_k Δ) − F(x − C_k Δ)) / (2 C_k Δ_q)`` and the step is
``x ← x − r_k g``, with ``r_k = R / (B + k)^0.602`` and ``C_k = C / k^0.101``,
``B = 0.1 K`` by default; bounded unknowns are projected back onto their
bounds after each step (Eq. 16). Two cost evaluations per iteration,
whatever the number of unknowns: that is SPSA's appeal.

Options beyond the paper, all off by default (the paper-faithful mode):

* ``gain_step=b`` — Spall's gain calibration: R is chosen so that the first
  step has magnitude ``b`` (per unknown, in scaled units), from the mean of
  ``|F(x₀ + CΔ) − F(x₀ − CΔ)| / 2C`` over ``gain_samples`` perturbations.
  Every component of one SPSA gradient estimate has that same magnitude, so
  the paper's rule "r₀·|g_s| ≤ b for the least sensitive unknown s" fixes R
  for all unknowns at once.
* ``scale`` — per-unknown scaling ``x = x₀ + s ⊙ y``: SPSA runs on y, so
  perturbations and steps are ``C_k s`` and ``r_k s g_y``. One R and one C
  cannot suit unknowns in mm, degrees and a dimensionless scale at once.
* ``average=q`` — average q independent gradient estimates per iteration.
* ``blocking=True`` — evaluate the cost at the proposed point and reject the
  step when it rises by more than ``blocking_tol`` (Spall's "blocking").

Results are :class:`scipy.optimize.OptimizeResult` objects, as from
``least_squares``; ``history`` holds ``F(x_k)`` per iteration (the paper's
Fig. 5). Running out of iterations is the normal end (``status`` 1); a
non-finite cost ends the run with ``success=False`` (``status`` 2); a
callback raising ``StopIteration`` ends it with ``status`` −2.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import OptimizeResult

log = logging.getLogger(__name__)

#: Spall's recommended exponents (Eqs. 9 and 10).
ALPHA = 0.602
GAMMA = 0.101

STATUS_MESSAGES: dict[int, str] = {
    1: "completed the requested number of iterations",
    2: "the cost became non-finite; stopped",
    -2: "stopped by the callback",
}


def _bounds_arrays(
    bounds: Sequence[tuple[float | None, float | None]] | Any | None, n: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    lo = np.full(n, -np.inf)
    hi = np.full(n, np.inf)
    if bounds is None:
        return lo, hi
    if hasattr(bounds, "lb") and hasattr(bounds, "ub"):  # scipy.optimize.Bounds
        lo = np.broadcast_to(np.asarray(bounds.lb, dtype=np.float64), (n,)).copy()
        hi = np.broadcast_to(np.asarray(bounds.ub, dtype=np.float64), (n,)).copy()
    else:
        pairs = list(bounds)
        if len(pairs) != n:
            raise ValueError(f"`bounds` must have one (low, high) pair per unknown ({n})")
        for i, pair in enumerate(pairs):
            if len(pair) != 2:
                raise ValueError(f"`bounds[{i}]` must be a (low, high) pair, got {pair!r}")
            lo[i] = -np.inf if pair[0] is None else float(pair[0])
            hi[i] = np.inf if pair[1] is None else float(pair[1])
    if np.any(lo > hi):
        raise ValueError("`bounds` must have low <= high for every unknown")
    return lo, hi


def _positive(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"`{name}` must be a positive finite number, got {value!r}")
    return v


def _start(x0: ArrayLike) -> NDArray[np.float64]:
    x = np.array(x0, dtype=np.float64)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"`x0` must be a non-empty 1-D array, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("`x0` must be finite")
    return x


@dataclass(frozen=True)
class _Gains:
    """The validated gains of Eqs. 9 and 10 (R apart: it may be calibrated)."""

    iterations: int
    C: float
    B: float
    alpha: float
    gamma: float
    average: int

    def settings(
        self, R: float, *, blocking: bool, scaled: bool, gain_step: float | None
    ) -> dict[str, Any]:
        """The gains actually used, for the result's ``settings``."""
        return {
            "method": "spsa",
            "iterations": self.iterations,
            "R": float(R),
            "C": self.C,
            "B": self.B,
            "alpha": self.alpha,
            "gamma": self.gamma,
            "average": self.average,
            "blocking": bool(blocking),
            "scaled": scaled,
            "gain_step": gain_step,
        }


@dataclass
class _Best:
    """The lowest cost seen so far and where."""

    x: NDArray[np.float64]
    f: float

    def offer(self, x: NDArray[np.float64], f: float) -> None:
        if f < self.f:
            self.x, self.f = x.copy(), f


def _gains(
    iterations: int, C: float, B: float | None, alpha: float, gamma: float, average: int
) -> _Gains:
    if int(iterations) != iterations or iterations < 1:
        raise ValueError(f"`iterations` must be a positive integer, got {iterations!r}")
    b = 0.1 * int(iterations) if B is None else float(B)
    if not math.isfinite(b) or b < 0:
        raise ValueError(f"`B` must be a non-negative finite number, got {B!r}")
    if int(average) != average or average < 1:
        raise ValueError(f"`average` must be a positive integer, got {average!r}")
    return _Gains(
        iterations=int(iterations),
        C=_positive("C", C),
        B=b,
        alpha=_positive("alpha", alpha),
        gamma=_positive("gamma", gamma),
        average=int(average),
    )


class _Evaluator:
    """The cost on a batch of points (P, n) -> (P,), counting evaluations."""

    def __init__(self, fun: Callable[..., Any], vectorized: bool) -> None:
        self.fun = fun
        self.vectorized = vectorized
        self.count = 0

    def __call__(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        self.count += points.shape[0]
        if not self.vectorized:
            return np.array([float(self.fun(p)) for p in points])
        values = np.asarray(self.fun(points), dtype=np.float64).reshape(-1)
        if values.shape != (points.shape[0],):
            raise ValueError(
                f"vectorized `fun` returned shape {values.shape} for {points.shape[0]} points"
            )
        return values


def _calibrated_r(
    evaluate: _Evaluator,
    x: NDArray[np.float64],
    s: NDArray[np.float64],
    gains: _Gains,
    gain_step: float,
    gain_samples: int,
    gen: np.random.Generator,
) -> float:
    """Spall's gain calibration: the R whose first step has magnitude ``gain_step``."""
    b = _positive("gain_step", gain_step)
    if int(gain_samples) != gain_samples or gain_samples < 1:
        raise ValueError(f"`gain_samples` must be a positive integer, got {gain_samples!r}")
    half = int(gain_samples)
    deltas = 2.0 * gen.integers(0, 2, size=(half, x.size)) - 1.0
    c = gains.C
    vals = evaluate(np.concatenate((x + c * s * deltas, x - c * s * deltas)))
    magnitude = float(np.mean(np.abs(vals[:half] - vals[half:]))) / (2.0 * c)
    if not math.isfinite(magnitude) or magnitude == 0.0:
        raise ValueError(
            "gain calibration failed: the cost does not change under perturbations of size C"
        )
    return b * (gains.B + 1.0) ** gains.alpha / magnitude


@dataclass(frozen=True)
class _Walk:
    """How the iterates move: scaling, bounds, perturbations, blocking, history, callback."""

    s: NDArray[np.float64]
    lo: NDArray[np.float64]
    hi: NDArray[np.float64]
    gen: np.random.Generator
    blocking: bool
    blocking_tol: float
    evaluate_iterates: bool
    callback: Callable[[OptimizeResult], Any] | None


def _iterate(
    evaluate: _Evaluator, x: NDArray[np.float64], gains: _Gains, R: float, walk: _Walk
) -> tuple[NDArray[np.float64], int, int, NDArray[np.float64], _Best]:
    """Eqs. 6–10, 15, 16 for K iterations: the final x, nit, status, history, best."""
    n = x.size
    history = np.full(gains.iterations + 1, np.nan)
    best = _Best(x.copy(), np.inf)
    status = 1
    nit = 0
    average = gains.average
    for k in range(1, gains.iterations + 1):
        ck = gains.C / k**gains.gamma
        rk = R / (gains.B + k) ** gains.alpha
        deltas = 2.0 * walk.gen.integers(0, 2, size=(average, n)) - 1.0  # Eq. 7: Bernoulli ±1
        step = ck * walk.s * deltas
        if walk.evaluate_iterates:  # x_k rides along with the perturbations, for the history
            vals = evaluate(np.concatenate((x + step, x - step, x[None, :])))
            f_current = float(vals[-1])
            best.offer(x, f_current)
        else:
            pts = np.concatenate((x + step, x - step))
            vals = evaluate(pts)
            if k == 1:  # the start, once
                best = _Best(x.copy(), float(evaluate(x[None, :])[0]))
            low = int(np.argmin(vals))
            f_current = float(vals[low])
            best.offer(pts[low], f_current)
        history[k - 1] = f_current
        if not np.all(np.isfinite(vals)):
            status = 2
            nit = k - 1
            break
        diff = vals[:average] - vals[average : 2 * average]
        g = np.mean(diff[:, None] / (2.0 * ck * deltas), axis=0)  # gradient in y = x / s
        proposal = np.clip(x - rk * walk.s * g, walk.lo, walk.hi)  # Eq. 15, then Eq. 16
        if not walk.blocking:
            x = proposal
        else:
            f_new = evaluate(proposal[None, :])[0]
            if math.isfinite(f_new) and f_new <= f_current + walk.blocking_tol:
                x = proposal
        nit = k
        if walk.callback is not None:
            try:
                walk.callback(OptimizeResult(x=x.copy(), fun=f_current, nit=k))
            except StopIteration:
                status = -2
                break
    f_final = float(evaluate(x[None, :])[0])
    history[nit] = f_final
    if math.isfinite(f_final):
        best.offer(x, f_final)
    else:
        status = 2
    history = history[: nit + 1]
    return x, nit, status, history, best


# The paper's gains and SciPy's minimize options, each keyword-only with its
# default (as scipy.optimize.minimize takes them): a bundle would hide them.
def minimize_spsa(  # noqa: PLR0913
    fun: Callable[..., Any],
    x0: ArrayLike,
    *,
    iterations: int = 700,
    R: float | None = None,
    C: float = 0.01,
    B: float | None = None,
    alpha: float = ALPHA,
    gamma: float = GAMMA,
    bounds: Sequence[tuple[float | None, float | None]] | Any | None = None,
    scale: ArrayLike | None = None,
    average: int = 1,
    blocking: bool = False,
    blocking_tol: float = 0.0,
    gain_step: float | None = None,
    gain_samples: int = 8,
    rng: np.random.Generator | int | None = None,
    vectorized: bool = False,
    callback: Callable[[OptimizeResult], Any] | None = None,
    evaluate_iterates: bool = True,
) -> OptimizeResult:
    """Minimise ``fun`` by SPSA (see the module docstring for the method).

    Parameters
    ----------
    fun
        ``fun(x) -> float``; with ``vectorized=True`` instead
        ``fun(xs (P, n)) -> (P,)``, which lets one call evaluate both
        perturbations (and the history point) together.
    x0
        Starting point (n,); projected onto ``bounds`` first.
    iterations
        K, the number of iterations.
    R, C, B, alpha, gamma
        Gains of Eqs. 9 and 10. ``R`` is required unless ``gain_step`` is
        given; ``B`` defaults to ``0.1 * iterations``.
    bounds
        ``(low, high)`` per unknown (``None`` for none) or a
        ``scipy.optimize.Bounds``; enforced by projection (Eq. 16).
    scale, average, blocking, blocking_tol, gain_step, gain_samples
        The options beyond the paper; see the module docstring.
    rng
        ``numpy.random.Generator`` (or a seed) for the perturbations.
    callback
        Called after each iteration with an ``OptimizeResult`` holding ``x``,
        ``fun`` and ``nit``; raising ``StopIteration`` stops the run.
    evaluate_iterates
        Evaluate F(x_k) at every iteration (the history of the paper's
        Fig. 5). ``False`` evaluates only the two perturbed points, a third
        fewer evaluations: ``history`` then holds the lower of the two, and
        ``x_best`` is the best point evaluated (start and end included),
        perturbed points among them.

    Returns
    -------
    OptimizeResult
        ``x, fun, nit, nfev, status, success, message, history`` (F(x_k) for
        k = 0…nit), ``x_best``/``fun_best`` (the lowest cost seen in the
        history) and ``settings`` (the gains actually used).
    """
    x = _start(x0)
    n = x.size
    gains = _gains(iterations, C, B, alpha, gamma, average)
    s = np.ones(n) if scale is None else np.asarray(scale, dtype=np.float64)
    if s.shape != (n,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise ValueError(f"`scale` must be {n} positive finite numbers")
    if R is None and gain_step is None:
        raise ValueError("give `R` (Eq. 9) or `gain_step` (Spall's gain calibration)")
    lo, hi = _bounds_arrays(bounds, n)
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    if R is not None:
        R = _positive("R", R)
    evaluate = _Evaluator(fun, vectorized)
    x = np.clip(x, lo, hi)
    if gain_step is not None:
        R = _calibrated_r(evaluate, x, s, gains, gain_step, gain_samples, gen)
    assert R is not None

    x, nit, status, history, best = _iterate(
        evaluate,
        x,
        gains,
        R,
        _Walk(s, lo, hi, gen, blocking, blocking_tol, evaluate_iterates, callback),
    )
    f_final = float(history[-1])
    log.debug(
        "SPSA: %d iterations, %d evaluations, F %.6g -> %.6g",
        nit,
        evaluate.count,
        history[0],
        f_final,
    )
    settings = gains.settings(R, blocking=blocking, scaled=scale is not None, gain_step=gain_step)
    return OptimizeResult(
        x=x,
        fun=f_final,
        nit=nit,
        nfev=evaluate.count,
        status=status,
        success=status > 0 and status != 2,
        message=STATUS_MESSAGES[status],
        history=history,
        x_best=best.x,
        fun_best=best.f,
        settings=settings,
    )
