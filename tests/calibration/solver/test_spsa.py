"""SPSA on test functions with known optima, with and without noise, every option."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import OptimizeResult

from idcmm.calibration.solver.spsa import minimize_spsa

X_STAR = np.array([1.0, -2.0, 0.5, 3.0, -1.5, 0.25])


def quadratic(x: np.ndarray) -> float:
    return float(np.sum((x - X_STAR) ** 2))


def quadratic_many(xs: np.ndarray) -> np.ndarray:
    return np.sum((xs - X_STAR) ** 2, axis=1)


def test_one_step_is_eq_15_with_the_gains_of_eqs_9_and_10() -> None:
    # A linear cost: the gradient estimate is known in closed form for a given delta.
    g = np.array([0.3, -1.2, 2.0])
    x0 = np.array([0.5, 0.1, -0.2])
    seen: list[np.ndarray] = []
    minimize_spsa(
        lambda x: float(g @ x),
        x0,
        iterations=1,
        R=0.2,
        C=0.05,
        rng=np.random.default_rng(7),
        callback=lambda r: seen.append(r.x),
    )
    delta = 2.0 * np.random.default_rng(7).integers(0, 2, size=(1, 3))[0] - 1.0
    c1 = 0.05 / 1**0.101
    r1 = 0.2 / (0.1 + 1) ** 0.602  # B = 0.1 K with K = 1
    ghat = (g @ (x0 + c1 * delta) - g @ (x0 - c1 * delta)) / (2 * c1 * delta)
    np.testing.assert_allclose(seen[0], x0 - r1 * ghat, rtol=0, atol=1e-15)


def test_quadratic_converges_noise_free_and_records_history() -> None:
    res = minimize_spsa(quadratic, np.zeros(6), iterations=600, R=0.5, C=0.1, rng=1)
    assert res.success and res.status == 1 and res.nit == 600
    np.testing.assert_allclose(res.x, X_STAR, atol=1e-3)
    assert res.history.shape == (601,)
    assert res.history[0] == pytest.approx(quadratic(np.zeros(6)))
    assert res.history[-1] == pytest.approx(res.fun)
    assert res.nfev == 600 * 3 + 1


def test_quadratic_with_measurement_noise() -> None:
    noise = np.random.default_rng(99)

    def noisy(x: np.ndarray) -> float:
        return quadratic(x) + noise.normal(0.0, 0.01)  # Eq. 5: f = L + eps

    res = minimize_spsa(noisy, np.zeros(6), iterations=2000, R=0.5, C=0.2, rng=2)
    assert np.max(np.abs(res.x - X_STAR)) < 0.05


def test_vectorized_gives_the_same_run() -> None:
    a = minimize_spsa(quadratic, np.zeros(6), iterations=50, R=0.5, C=0.1, rng=3)
    b = minimize_spsa(
        quadratic_many, np.zeros(6), iterations=50, R=0.5, C=0.1, rng=3, vectorized=True
    )
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.history, b.history)


def test_seeded_runs_repeat_and_seeds_differ() -> None:
    a = minimize_spsa(quadratic, np.zeros(6), iterations=30, R=0.5, C=0.1, rng=5)
    b = minimize_spsa(quadratic, np.zeros(6), iterations=30, R=0.5, C=0.1, rng=5)
    c = minimize_spsa(quadratic, np.zeros(6), iterations=30, R=0.5, C=0.1, rng=6)
    np.testing.assert_array_equal(a.x, b.x)
    assert not np.array_equal(a.x, c.x)


def test_bounds_are_projected_as_eq_16() -> None:
    # the optimum of x[3] = 3 lies outside [-1, 2]: the solution sits on the bound
    bounds = [(None, None)] * 3 + [(-1.0, 2.0)] + [(None, None)] * 2
    seen: list[np.ndarray] = []
    res = minimize_spsa(
        quadratic,
        np.zeros(6),
        iterations=600,
        R=0.5,
        C=0.1,
        bounds=bounds,
        rng=4,
        callback=lambda r: seen.append(r.x),
    )
    assert res.x[3] == 2.0
    assert all(-1.0 <= x[3] <= 2.0 for x in seen)
    # the active bound's gradient (-2) leaks into the other estimates as zero-mean
    # noise of size r_k * 2, so the free unknowns end only within ~0.1 of the optimum
    np.testing.assert_allclose(np.delete(res.x, 3), np.delete(X_STAR, 3), atol=0.25)
    free = minimize_spsa(quadratic, np.zeros(6), iterations=600, R=0.5, C=0.1, rng=4)
    assert free.x[3] == pytest.approx(3.0, abs=1e-3)


def test_scaling_rescues_an_ill_scaled_problem() -> None:
    s = np.array([1e-3, 1e-2, 1.0, 10.0, 100.0, 1.0])

    def f(x: np.ndarray) -> float:
        return float(np.sum(((x - X_STAR * s) / s) ** 2))

    plain = minimize_spsa(f, np.zeros(6), iterations=600, R=1e-6, C=1e-4, rng=8)
    scaled = minimize_spsa(f, np.zeros(6), iterations=600, R=0.5, C=0.1, scale=s, rng=8)
    np.testing.assert_allclose(scaled.x / s, X_STAR, atol=1e-3)
    # one small R (needed so the 1e-3 unknown does not blow up) leaves the big ones unmoved
    assert plain.fun > 100 * scaled.fun
    assert abs(plain.x[4] / s[4] - X_STAR[4]) > 1.0


def test_gain_calibration_makes_the_first_step_b() -> None:
    # one unknown, linear cost: |F(x+C) - F(x-C)| / 2C is exactly |g|, so step 1 is b
    seen: list[np.ndarray] = []
    res = minimize_spsa(
        lambda x: 4.0 * float(x[0]),
        np.array([1.0]),
        iterations=10,
        C=0.1,
        gain_step=0.05,
        rng=0,
        callback=lambda r: seen.append(r.x),
    )
    assert abs(seen[0][0] - 1.0) == pytest.approx(
        0.05 * (1.0 + 1.0) ** 0.602 / (1.0 + 1.0) ** 0.602
    )
    assert res.settings["R"] == pytest.approx(0.05 * 2.0**0.602 / 4.0)
    # and it finds a workable R for the quadratic without being told one
    q = minimize_spsa(quadratic, np.zeros(6), iterations=800, C=0.1, gain_step=0.5, rng=9)
    np.testing.assert_allclose(q.x, X_STAR, atol=1e-2)


def test_averaging_reduces_the_noise_of_the_result() -> None:
    def run(average: int, seed: int) -> float:
        noise = np.random.default_rng(1000 + seed)

        def noisy(x: np.ndarray) -> float:
            return quadratic(x) + noise.normal(0.0, 0.05)

        r = minimize_spsa(
            noisy, np.zeros(6), iterations=300, R=0.3, C=0.1, average=average, rng=seed
        )
        assert r.nfev == 300 * (2 * average + 1) + 1
        return float(np.sum((r.x - X_STAR) ** 2))

    single = np.mean([run(1, s) for s in range(8)])
    averaged = np.mean([run(6, s) for s in range(8)])
    assert averaged < 0.5 * single


def test_blocking_never_accepts_a_rise() -> None:
    # too big a gain oscillates without blocking; with it the history cannot rise
    wild = minimize_spsa(quadratic, np.zeros(6), iterations=200, R=3.0, C=0.1, rng=11)
    blocked = minimize_spsa(
        quadratic, np.zeros(6), iterations=200, R=3.0, C=0.1, blocking=True, rng=11
    )
    assert np.any(np.diff(wild.history) > 0)
    assert np.all(np.diff(blocked.history) <= 0)
    assert blocked.fun < quadratic(np.zeros(6))
    assert blocked.nfev == 200 * 4 + 1


def test_callback_stop_and_divergence_are_results_not_exceptions() -> None:
    def stop(r: OptimizeResult) -> None:
        if r.nit == 5:
            raise StopIteration

    res = minimize_spsa(quadratic, np.zeros(6), iterations=100, R=0.5, C=0.1, rng=0, callback=stop)
    assert res.status == -2 and res.nit == 5 and res.history.shape == (6,)

    def blows_up(x: np.ndarray) -> float:
        return float("inf") if np.abs(x).max() > 10 else quadratic(x)

    bad = minimize_spsa(blows_up, np.zeros(6), iterations=100, R=1e3, C=0.1, rng=0)
    assert bad.status == 2 and not bad.success and "non-finite" in bad.message


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"x0": np.zeros((2, 2))}, "x0"),
        ({"iterations": 0}, "iterations"),
        ({"C": -1.0}, "C"),
        ({"R": None}, "gain_step"),
        ({"scale": np.ones(3)}, "scale"),
        ({"bounds": [(0, 1)]}, "bounds"),
        ({"average": 0}, "average"),
    ],
)
def test_bad_input_names_the_argument(kwargs: dict, name: str) -> None:
    args = {"x0": np.zeros(6), "R": 0.1, "C": 0.1, **kwargs}
    x0 = args.pop("x0")
    with pytest.raises(ValueError, match=f"`{name}`"):
        minimize_spsa(quadratic, x0, **args)


def test_without_iterate_evaluations_the_best_evaluated_point_is_kept() -> None:
    calls: list[int] = []

    def fun(xs: np.ndarray) -> np.ndarray:
        calls.append(xs.shape[0])
        return np.sum((xs - 3.0) ** 2, axis=1)

    res = minimize_spsa(
        fun, np.zeros(4), iterations=50, R=0.1, C=0.1, rng=3, vectorized=True,
        evaluate_iterates=False,
    )  # fmt: skip
    assert res.nfev == 2 * 50 + 2  # two per iteration, the start and the end once
    assert sorted(set(calls)) == [1, 2]
    assert res.fun_best <= min(res.history.min(), 36.0)
    assert float(fun(res.x_best[None])[0]) == pytest.approx(res.fun_best)
