"""Articulation residuals against a hand-worked chain and finite differences; the cone-seat plan."""

from __future__ import annotations

import numpy as np
import pytest

from idcmm.calibration.model import PARAMETER_NAMES, KinematicModel
from idcmm.calibration.planning.articulations import articulation_information, plan_cone_seats
from idcmm.calibration.presets import load_preset
from idcmm.calibration.solver.articulation import ArticulationCost

RNG = np.random.default_rng(7)


def planar_arm(hx: float, hz: float) -> KinematicModel:
    """Five coaxial joints, no lengths: the tip is Rz(γ1 + … + γ5) · (hx, 0, hz)."""
    x = np.zeros(29)
    x[20:25] = 1.0  # f
    x[25], x[27], x[28] = hx, hz, 40.0
    return KinematicModel.from_vector(x)


def test_residuals_by_hand() -> None:
    # Two articulations: joint angles summing to 0° and to 90°. Tips (hx, 0, hz) and
    # (0, hx, hz); their mean (hx/2, hx/2, hz); residuals ±(hx/2, −hx/2, 0).
    arm = planar_arm(10.0, 5.0)
    q = np.array([[0.0, 0.0, 0.0, 0.0, 0.0], [30.0, 20.0, 40.0, 0.0, 0.0]])
    cost = ArticulationCost.build({3: q})
    x = arm.to_vector()
    np.testing.assert_allclose(cost.points(x), [[10, 0, 5], [0, 10, 5]], atol=1e-12)
    np.testing.assert_allclose(cost.centres(cost.points(x)), [[5, 5, 5]], atol=1e-12)
    np.testing.assert_allclose(cost.residuals(x), [[5, -5, 0], [-5, 5, 0]], atol=1e-12)
    assert cost.spread(x) == pytest.approx([np.hypot(5, 5)])
    # hz moves both tips alike (up the common axis): no residual change at the mean.
    r, dp = cost.residuals_and_jacobian(x, [[5.0, 5.0, 5.0]])
    np.testing.assert_allclose(r, [[5, -5, 0], [-5, 5, 0]], atol=1e-12)
    hx, hz = PARAMETER_NAMES.index("hx"), PARAMETER_NAMES.index("hz")
    np.testing.assert_allclose(dp[:, :, hz], [[0, 0, 1], [0, 0, 1]], atol=1e-12)
    # d p / d hx is the rotated x axis: (1, 0, 0) and (0, 1, 0)
    np.testing.assert_allclose(dp[:, :, hx], [[1, 0, 0], [0, 1, 0]], atol=1e-12)
    # d p / d θ1 (per degree) is the tip turned a quarter about z, times π/180
    g = cost.reading_jacobian(x)
    np.testing.assert_allclose(g[0, :, 0], np.array([0.0, 10.0, 0.0]) * np.pi / 180, atol=1e-12)
    np.testing.assert_allclose(g[1, :, 3], np.array([-10.0, 0.0, 0.0]) * np.pi / 180, atol=1e-12)


def test_weighted_centre_is_the_minimiser() -> None:
    q = RNG.uniform(0, 360, (6, 5))
    cost = ArticulationCost.build({0: q[:3], 1: q[3:]})
    x = load_preset("paper-true").to_vector()
    p = cost.points(x)
    a = RNG.normal(size=(6, 3, 3))
    info = a @ np.transpose(a, (0, 2, 1)) + 0.1 * np.eye(3)
    c = cost.centres(p, info)

    def f(cs: np.ndarray) -> float:
        r = p - cs[cost.place]
        return float(np.einsum("ni,nij,nj->", r, info, r))

    for _ in range(20):  # any other centre costs more
        assert f(c) < f(c + RNG.normal(scale=0.01, size=c.shape))
    np.testing.assert_allclose(cost.centres_many(p[None], info)[0], c, atol=1e-9)
    np.testing.assert_allclose(cost.points_many(x[None])[0], p, atol=1e-9)


def test_jacobian_against_finite_differences() -> None:
    truth = load_preset("paper-true")
    q = RNG.uniform(0, 360, (8, 5))
    cost = ArticulationCost.build({0: q[:4], 5: q[4:]}, beta_deg=truth.beta_deg)
    x = truth.to_vector()
    c = RNG.normal(size=(2, 3))
    _, dp = cost.residuals_and_jacobian(x, c)
    for k in range(29):
        h = 1e-6 * max(1.0, abs(x[k]))
        e = np.zeros(29)
        e[k] = h
        fd = (cost.residuals(x + e, c) - cost.residuals(x - e, c)) / (2 * h)
        np.testing.assert_allclose(dp[:, :, k], fd, atol=1e-6, err_msg=PARAMETER_NAMES[k])
    g = cost.reading_jacobian(x)
    for j in range(5):
        shifted = []
        for s in (1e-5, -1e-5):
            qq = q.copy()
            qq[:, j] += s
            moved = ArticulationCost.build({0: qq[:4], 5: qq[4:]}, beta_deg=truth.beta_deg)
            shifted.append(moved.points(x))
        np.testing.assert_allclose(g[:, :, j], (shifted[0] - shifted[1]) / 2e-5, atol=1e-6)


def test_a_place_with_one_articulation_is_refused() -> None:
    with pytest.raises(ValueError, match=r"place 2: .* at least 2"):
        ArticulationCost.build({2: np.zeros((1, 5))})


def test_cone_seat_plan_covers_both_heights_postures_and_tilts() -> None:
    nominal = load_preset("paper-nominal")
    plan = plan_cone_seats(nominal, places=4, articulations=8, seed=3)
    again = plan_cone_seats(nominal, places=4, articulations=8, seed=3)
    assert [p.to_json() for p in plan] == [p.to_json() for p in again]
    assert [p.point_mm[2] for p in plan] == [30.0, 80.0, 30.0, 80.0]
    for place in plan:
        assert len(place.articulations) == 8
        assert {a.wrist_flipped for a in place.articulations} == {False, True}
        tilts = [a.tilt_deg for a in place.articulations]
        assert max(tilts) <= 30.0 + 1e-6 and max(tilts) > 20.0 and min(tilts) >= 15.0 - 1e-6
        leans = [a.toward_deg for a in place.articulations if a.tilt_deg > 5]
        assert len({int(v // 90) for v in leans}) >= 3  # leaning several ways, not one
        # every articulation of the plan puts the planning model's tip on the place's point
        tips, _ = nominal.tip_and_axis(
            np.array([readings(nominal, a.gamma_deg) for a in place.articulations])
        )
        np.testing.assert_allclose(tips, np.broadcast_to(place.point_mm, tips.shape), atol=1e-6)


def test_articulations_see_the_tip_offset_along_the_stylus() -> None:
    nominal = load_preset("paper-nominal")
    plan = plan_cone_seats(nominal, places=2, articulations=6, seed=1)
    names = ["hz"]
    info = sum(
        articulation_information(
            nominal,
            np.array([readings(nominal, a.gamma_deg) for a in p.articulations]),
            names=names,
        )
        for p in plan
    )
    # tilting the stylus by ~30° moves the tip across by ~sin(30°) per mm of hz
    assert float(info[0, 0]) > 1.0


def readings(model: KinematicModel, gamma: tuple[float, ...]) -> np.ndarray:
    from idcmm.calibration.ik import readings_from_gamma

    return readings_from_gamma(model, np.array([gamma]))[0]
