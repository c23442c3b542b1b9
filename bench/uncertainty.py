"""Honest uncertainty: each stated ``u`` against the true error, where the true arm is known.

Two designs: the one ``idcmmd calibrate`` plans by default (read from
:class:`~idcmm.daemon.bench.options.CalibrateOptions`, so it cannot drift:
18 training and 3 validation locations, 8 repeat pairs, 6 cone-seat places
trained on and 2 held out, 6 articulations each, the 3DX's encoders), and one
the defaults were not chosen on (another true arm, other plate heights, more
locations, 3 cone-seat places held out at heights of their own). Each is
planned once as the guided flow plans a session (:func:`plan`); then each
replicate takes the plan's poses a little elsewhere, as another session would
(:func:`moved`: without it the encoders' rounding, larger than the reading
noise, would be mostly the same in every replicate), draws new reading noise
for a whole session (hole pairs, repeats, articulations, the arm's encoder
counts), solves it with ``calibrate_session`` (default method) and takes,
with the calibration it wrote:

* **held-out points**: readings the calibration never saw (the validation
  locations' two holes, ``--held-out-locations`` more random locations where
  a user would measure, and the held-out cone-seat places' articulations),
  each re-processed into a point and its ``u`` (:mod:`idcmm.calibration.uncertainty`);
  the error is the point minus the true tip. Both are in the calibration's
  base frame: ``d1`` and ``e1`` are that frame's convention (a rotation about
  and a shift along joint 1's axis that no fixture sees), so the true tip is
  the true arm's with those two set to the calibration's;
* **spheres**: 20-point captures of a reference sphere (diameter 25.4 mm,
  a 1 mm ball whose true radius is off by a draw of the ball's stated
  uncertainty) placed at random in the planned working volume, probed as a
  user does, over a cap :data:`CAP_DEG` from its pole; fitted with
  ``fit_sphere``; the diameter's ``u`` with the calibration's part correlated
  across the points (:mod:`idcmm.calibration.features`). Spheres whose joint-1
  readings lie across its 0/360 are counted apart too (:func:`sphere_errors`).

Figures, per design: the RMS of the normalised errors (error ÷ u, per axis
for points) and the share with |error| ≤ 2u, per axis and for the 3-D error
(:func:`point_figures`). One calibration's error is common to all its points,
so a replicate, not a point, is one draw: each figure has its 95 % interval
over the replicates drawn again (:func:`replicate_interval`).

Several seeds (``--seeds 0,1,2,3,4``) run each as ``--seed`` does, then pool
every figure over them per design (:func:`run_seeds`): a seed is one plan
(and for the other design one true arm), its sessions the draws.

    python bench/uncertainty.py [--replicates 20] [--spheres 10] [--seed 0 | --seeds 0,1,2]
                                [--held-out-locations 12] [--same-poses]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from idcmm.calibration.features import fit_uncertainty
from idcmm.calibration.fixture import PAPER_HOLE_DISTANCE_MM, Placement
from idcmm.calibration.geometry import fit_sphere
from idcmm.calibration.ik import IK_TOLERANCE, readings_from_gamma, solve_pose, wrap_clearance
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.planning.articulations import plan_cone_seats
from idcmm.calibration.planning.design import make_plan
from idcmm.calibration.planning.placements import WRAP_MARGIN_DEG, plan_placements
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import read_session
from idcmm.calibration.simulation.experiment import write_session
from idcmm.calibration.simulation.virtual_arm import PAPER_NOISE_DEG, VirtualArm
from idcmm.calibration.solver.calibrate import calibrate_session
from idcmm.calibration.solver.noise import THREEDX_COUNTS_PER_REV
from idcmm.calibration.uncertainty import BALL_FORM_MM, point_uncertainty
from idcmm.daemon.bench.budget import fit_budget
from idcmm.daemon.bench.calibration_plan import parse_heights
from idcmm.daemon.bench.options import CalibrateOptions

Array = NDArray[np.float64]
SPHERE_DIAMETER_MM = 25.4
BALL_RADIUS_MM = 1.0
SPHERE_POINTS = 20
#: How far from the pole a sphere's capture reaches (deg): a hemisphere-ish cap, as a user
#: probes a reference sphere (the stylus still clears the sphere's stand below the equator).
CAP_DEG = 80.0
#: Where spheres are put: radius from the base axis (mm), azimuth (deg), height above the plate.
SPHERE_RADIUS_MM = (260.0, 380.0)
SPHERE_AZIMUTH_DEG = (-60.0, 60.0)  # the working volume the locations are planned over
#: How far each replicate moves the planned poses: every tip (a hole pair, a cone-seat place
#: together) by this much per axis (mm, sd) and every stylus by a tilt (deg, sd).
MOVE_MM = 1.0
TILT_DEG = 0.5
#: A moved pose further than this from its plan (deg, any joint) may have left the plan's
#: branch (near the wrist's singularity a small move turns joints 4 and 5 by a few degrees,
#: a flip by 180°): its group keeps the planned poses.
MAX_TURN_DEG = 10.0
#: The χ² (3 degrees of freedom) quantile of 95.45 %, the share a k = 2 interval covers in 1-D.
CHI2_3_K2 = 8.0249


@dataclass(frozen=True)
class Design:
    """One experiment: the true arm and what is measured (planned once, noise drawn anew).

    ``places`` cone-seat places are trained on; ``held_places`` more are held
    out, planned with them as the guided flow does (its last ones) unless
    ``held_heights_mm`` plans them apart, at those heights.
    """

    name: str
    truth: KinematicModel
    locations: int
    validation: int
    heights_mm: tuple[float, ...]
    places: int
    held_places: int
    articulations: int
    repeats: int
    noise_deg: float
    seed: int
    held_heights_mm: tuple[float, ...] | None = None


def perturbed_arm(seed: int) -> KinematicModel:
    """Table 2 moved by a draw of a machining error: 0.2 mm, 0.1°, 2e-4 of scale, per parameter."""
    base = load_preset("paper-true")
    rng = np.random.default_rng(seed)
    x = base.to_vector()
    sizes = np.array([0.2] * 5 + [0.1] * 5 + [0.2] * 5 + [0.1] * 5 + [2e-4] * 5 + [0.2] * 3 + [0])
    return KinematicModel.from_vector(x + rng.normal(size=x.size) * sizes, beta_deg=base.beta_deg)


def guided_default(seed: int) -> Design:
    """What ``idcmmd calibrate`` plans by default (:class:`CalibrateOptions` within its default
    bench-time budget, :func:`fit_budget`), on the paper arm."""
    o = fit_budget(CalibrateOptions()).apply(CalibrateOptions())
    return Design(
        "default (guided)",
        load_preset("paper-true"),
        o.locations,
        o.validation,
        parse_heights(o.heights),
        o.cone_places,
        o.cone_held_out,
        o.articulations,
        o.repeats,
        PAPER_NOISE_DEG,
        seed,
    )


def designs(seed: int) -> list[Design]:
    """The guided default, and one the defaults were not chosen on: another true arm, other
    plate heights, more locations, cone-seat places held out at heights of their own."""
    other = Design(
        "other arm and design",
        perturbed_arm(seed + 100),
        24,
        12,
        (45.0, 95.0),
        6,
        3,
        6,
        8,
        0.003,
        seed + 1,
        held_heights_mm=(70.0, 20.0, 120.0),
    )
    return [guided_default(seed), other]


@dataclass
class Plan:
    """The planned true joint angles of every reading a session and its held-out set take."""

    train: list[Placement]
    train_gamma: tuple[Array, Array]
    repeat_gamma: tuple[Array, Array]
    seats_gamma: list[Array]
    held_gamma: Array  # held-out holes and articulations, (M, 5)
    meta: dict[str, Any] = field(default_factory=dict)


def _gamma(arm: VirtualArm, placements: list[Placement]) -> tuple[Array, Array]:
    holes = [np.stack([p.holes_mm[h] for p in placements]) for h in (0, 1)]
    axes = np.stack([p.axis for p in placements])
    flips = np.array([p.wrist_flipped for p in placements])
    return tuple(arm.solve_ik(h, axes, wrist_flipped=flips) for h in holes)  # type: ignore[return-value]


def extra_placements(d: Design, arm: VirtualArm, n: int) -> list[Placement]:
    """``n`` random placements on the design's heights whose holes' readings are clear of
    their wrap (a planned session checks its own the same way)."""
    out: list[Placement] = []
    rng = np.random.default_rng(d.seed + 11)
    while len(out) < n:
        for p in plan_placements(
            n,
            rng,
            heights_mm=d.heights_mm,
            wrist_flip="alternate",
            hole_distance_mm=PAPER_HOLE_DISTANCE_MM,
            true_model=d.truth,
        ):
            try:
                gamma = np.vstack(_gamma(arm, [p]))
                readings_from_gamma(d.truth, gamma)
            except ValueError:
                continue
            if np.all(wrap_clearance(d.truth, gamma) > WRAP_MARGIN_DEG) and len(out) < n:
                out.append(p)
    return out


def plan(d: Design, extra_locations: int = 0) -> Plan:
    """The design's poses, planned as the guided flow plans a session (:mod:`.calibration_plan`):
    the hole pairs, the repeats at the first training placement, the cone-seat
    places; held out: the validation locations, the held-out places and ``extra_locations``
    more random locations (on the design's heights) where a user would measure."""
    arm = VirtualArm(d.truth, noise_deg=0.0)
    # the flow plans from the nominal; the truth keeps every reading clear of its wrap
    p = make_plan(
        d.truth,
        locations=d.locations,
        validation=d.validation,
        seed=d.seed,
        heights_mm=d.heights_mm,
    )
    train = [x.placement for x in p.training]
    held = [x.placement for x in p.validation]
    if extra_locations:
        held += extra_placements(d, arm, extra_locations)
    together = d.held_heights_mm is None
    seats = plan_cone_seats(
        d.truth,
        places=d.places + (d.held_places if together else 0),
        articulations=d.articulations,
        seed=d.seed,
        heights_mm=d.heights_mm,
    )
    held_seats = seats[d.places :]
    if not together:
        held_seats = plan_cone_seats(
            d.truth,
            places=d.held_places,
            articulations=d.articulations,
            seed=d.seed + 7,
            heights_mm=d.held_heights_mm,
        )
    r0, r1 = _gamma(arm, train[:1] * d.repeats)
    h0, h1 = _gamma(arm, held)
    held_arts = [np.array([a.gamma_deg for a in s.articulations]) for s in held_seats]
    return Plan(
        train,
        _gamma(arm, train),
        (r0, r1),
        [np.array([a.gamma_deg for a in s.articulations]) for s in seats[: d.places]],
        np.vstack([h0, h1, *held_arts]),
        {"placements": [x.to_json() for x in train]},
    )


def moved(
    truth: KinematicModel,
    gamma: Array,
    groups: NDArray[np.int64],
    rng: np.random.Generator,
    *,
    tilt_per_group: bool = False,
    move: bool = True,
) -> Array:
    """The planned poses (N, 5) as another session takes them: a little elsewhere.

    An operator never puts the arm at the same joint angles twice to within an
    encoder count (0.022–0.088°), and the reading noise (0.003–0.004°) is
    smaller than a count: at poses repeated exactly, most of a wrist reading's
    rounding error (70 % of its variance for joints 4 and 5) would be the same
    in every replicate, so the replicates would not sample the error a stated
    ``u`` describes. Each group of rows (a hole pair, a cone-seat place) has its
    tip moved alike by :data:`MOVE_MM`, each row (or each group, for a hole
    pair's parallel holes) its stylus tilted by :data:`TILT_DEG`; the arm is
    solved from the plan. A group some row of which moves more than
    :data:`MAX_TURN_DEG` or comes near the readings' wrap keeps its plan.
    Without ``move``, the plan itself (``--same-poses``).
    """
    if not move:
        return gamma
    tip, axis = truth.tip_and_axis(readings_from_gamma(truth, gamma))
    labels, inverse = np.unique(groups, return_inverse=True)
    shift = rng.normal(0.0, MOVE_MM, (labels.size, 3))[inverse]
    tilt = rng.normal(
        0.0, math.radians(TILT_DEG), (labels.size if tilt_per_group else len(gamma), 3)
    )
    axis = axis + (tilt[inverse] if tilt_per_group else tilt)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    new, err = solve_pose(truth, tip + shift, axis, gamma)
    bad = (
        (err > IK_TOLERANCE)
        | (np.max(np.abs(np.mod(new - gamma + 180.0, 360.0) - 180.0), axis=1) > MAX_TURN_DEG)
        | (wrap_clearance(truth, new) <= WRAP_MARGIN_DEG)
    )
    keep = np.isin(inverse, np.unique(inverse[bad]))
    new[keep] = gamma[keep]
    return new


def solve_replicate(
    d: Design, pl: Plan, rng: np.random.Generator, folder: Path, *, move: bool = True
) -> KinematicModel:
    """A whole session with new noise and its poses :func:`moved`, solved; the calibration
    as its file holds it."""
    arm = VirtualArm(d.truth, noise_deg=d.noise_deg, counts_per_rev=THREEDX_COUNTS_PER_REV, rng=rng)
    m = len(pl.train)
    pair = np.tile(np.arange(m), 2)
    g0, g1 = np.split(
        moved(d.truth, np.vstack(pl.train_gamma), pair, rng, tilt_per_group=True, move=move), 2
    )
    q0, q1 = arm.readings(g0), arm.readings(g1)
    one = np.zeros(2 * d.repeats, dtype=np.int64)  # one placement, measured again and again
    g0, g1 = np.split(
        moved(d.truth, np.vstack(pl.repeat_gamma), one, rng, tilt_per_group=True, move=move), 2
    )
    r0, r1 = arm.readings(g0), arm.readings(g1)
    spat = {
        k: arm.readings(moved(d.truth, g, np.zeros(len(g), dtype=np.int64), rng, move=move))
        for k, g in enumerate(pl.seats_gamma)
    }
    path = folder / f"train-{rng.integers(1 << 30)}.jsonl"
    write_session(
        path,
        pl.train,
        q0,
        q1,
        repeats=(r0, r1),
        spat=spat,
        rng=rng,
        meta=pl.meta,
        counts_per_rev=arm.recorded_counts_per_rev,
    )
    cal = calibrate_session(read_session(path), load_preset("paper-nominal"))
    return cal.model


def frame_truth(truth: KinematicModel, cal: KinematicModel) -> KinematicModel:
    """The true arm in the calibration's base frame: its d1 and e1 set to the calibration's."""
    x = truth.to_vector()
    xc = cal.to_vector()
    for i in (10, 15):  # d1, e1
        x[i] = xc[i]
    return KinematicModel.from_vector(x, beta_deg=truth.beta_deg)


def held_out_points(
    d: Design, pl: Plan, cal: KinematicModel, rng: np.random.Generator, *, move: bool = True
) -> tuple[Array, Array]:
    """Errors (M, 3) of the held-out readings re-processed with ``cal``, and their covariances.

    The held-out poses are the plan's :func:`moved`, each on its own.
    The true tip is the true arm's at its own noise-free readings, read in the
    calibration's base frame (:func:`frame_truth`): the frame turns with ``e1``,
    so the same readings, not the same joint angles, are compared (the angles
    would give the tip in the true arm's frame, off by the turn ``Δe1`` across
    the reach).
    """
    arm = VirtualArm(d.truth, noise_deg=d.noise_deg, counts_per_rev=THREEDX_COUNTS_PER_REV, rng=rng)
    gamma = moved(d.truth, pl.held_gamma, np.arange(len(pl.held_gamma)), rng, move=move)
    q = arm.readings(gamma)
    truth = frame_truth(d.truth, cal)
    true_tip, _ = truth.tip_and_axis(readings_from_gamma(d.truth, gamma))
    assert cal.covariance is not None
    u = point_uncertainty(cal, cal.covariance, q)
    return u.points_mm - true_tip, u.covariance


def point_figures(errors: Array, cov: Array) -> dict[str, Any]:
    """Per axis and for the 3-D error: RMS of error/u and the share inside k = 2.

    The norm is read two ways: ``|e| <= 2 u_norm`` with ``u_norm = sqrt(tr Σ)``
    (the radius a user draws from the three u's: it covers more than 95 %, about
    99 % for a round budget), and the ellipsoid ``eᵀ Σ⁻¹ e <= χ²₃(95.45 %)``,
    the 3-D coverage a k = 2 interval has in one dimension.
    """
    u = np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
    z = errors / u
    norm = np.linalg.norm(errors, axis=1) / np.sqrt(np.trace(cov, axis1=1, axis2=2))
    mahalanobis = np.einsum("ni,ni->n", errors, np.linalg.solve(cov, errors[:, :, None])[:, :, 0])
    return {
        **summary(z),
        "per_axis_rms": np.sqrt(np.mean(z**2, axis=0)).tolist(),
        "per_axis_coverage_k2": np.mean(np.abs(z) <= 2.0, axis=0).tolist(),
        "norm_coverage_k2": float(np.mean(norm <= 2.0)),
        "ellipsoid_coverage_95": float(np.mean(mahalanobis <= CHI2_3_K2)),
    }


def sphere_gamma(truth: KinematicModel, rng: np.random.Generator) -> Array:
    """The true joint angles (20, 5) touching a sphere put at random in front of the arm."""
    arm = VirtualArm(truth, noise_deg=0.0)
    reach = SPHERE_DIAMETER_MM / 2 + BALL_RADIUS_MM
    while True:
        r, az = rng.uniform(*SPHERE_RADIUS_MM), math.radians(rng.uniform(*SPHERE_AZIMUTH_DEG))
        centre = np.array([r * math.cos(az), r * math.sin(az), rng.uniform(30.0, 90.0)])
        # a user's capture of a reference sphere: the pole and the rest spread evenly over
        # the cap down to CAP_DEG from it (uniform in solid angle), not a narrow ring
        cos_polar = rng.uniform(math.cos(math.radians(CAP_DEG)), 1.0, SPHERE_POINTS - 1)
        polar = np.concatenate(([0.0], np.arccos(cos_polar)))
        turn = np.radians(rng.uniform(0.0, 360.0, SPHERE_POINTS))
        normals = np.column_stack(
            (np.sin(polar) * np.cos(turn), np.sin(polar) * np.sin(turn), np.cos(polar))
        )
        try:
            gamma = arm.solve_ik(centre + reach * normals, -normals)
            readings_from_gamma(truth, gamma)
        except ValueError:
            continue
        if np.all(wrap_clearance(truth, gamma) > WRAP_MARGIN_DEG):
            return gamma


def across_wrap(readings_deg: Array) -> bool:
    """Whether the shortest arc holding these readings (deg, one joint) contains 0/360."""
    r = np.sort(np.mod(readings_deg, 360.0))
    gaps = np.append(np.diff(r), 360.0 - (r[-1] - r[0]))
    return bool(np.argmax(gaps) != gaps.size - 1)


def sphere_errors(
    d: Design, cal: KinematicModel, rng: np.random.Generator, n: int
) -> list[tuple[float, float, bool]]:
    """(error, u, across a wrap) of the diameter of ``n`` spheres, each from 20 fresh readings.

    *Across a wrap*: the sphere's joint-1 readings lie on both sides of its 0/360
    (:func:`across_wrap`; it lies in front of the paper arm). A calibration's scale
    error ``δf`` then moves those points by ``δf · 360°`` apart from the rest
    (millimetres), far beyond where the fit is linear in its points.
    """
    out = []
    ball = BALL_RADIUS_MM + BALL_FORM_MM * rng.normal()  # one true ball for the replicate
    arm = VirtualArm(d.truth, noise_deg=d.noise_deg, counts_per_rev=THREEDX_COUNTS_PER_REV, rng=rng)
    assert cal.covariance is not None
    for _ in range(n):
        gamma = sphere_gamma(d.truth, rng)
        # the planned poses seat a ball of the nominal radius; the true ball is a little off,
        # so its contact lies (ball − nominal) further along the stylus than the centre says
        q = arm.readings(gamma)
        u = point_uncertainty(cal, cal.covariance, q, ball_radius_mm=BALL_RADIUS_MM)
        fit = fit_sphere(u.points_mm)
        quantity = {x.name: x for x in fit_uncertainty("sphere", fit, u)}["diameter_mm"]
        true_diameter = SPHERE_DIAMETER_MM - 2 * (ball - BALL_RADIUS_MM)
        wraps = across_wrap(q[:, 0])
        out.append((float(fit.params["diameter_mm"]) - true_diameter, quantity.u[0], wraps))
    return out


def summary(z: Array) -> dict[str, float]:
    z = np.asarray(z, dtype=np.float64).ravel()
    return {
        "n": int(z.size),
        "rms": rms(z),
        "coverage_k2": within_2u(z),
    }


def replicate_interval(
    parts: list[Array], stat: Any, rng: np.random.Generator, draws: int = 2000
) -> list[float]:
    """The 95 % interval of ``stat`` over the replicates drawn again with replacement.

    One calibration's error is common to all its points, so a replicate, not a
    point, is the independent draw: the interval is as wide as the replicate
    count allows (with 40, about ±6 % on a 95 % coverage).
    """
    values = [
        stat(np.concatenate([parts[i] for i in rng.integers(len(parts), size=len(parts))]))
        for _ in range(draws)
    ]
    return [float(v) for v in np.percentile(values, [2.5, 97.5])]


def rms(z: Array) -> float:
    """RMS of ``z`` (NaN for none: a resample of sessions without a sphere clear of a wrap)."""
    return float(np.sqrt(np.mean(np.square(z)))) if np.size(z) else math.nan


def within_2u(z: Array) -> float:
    """Share of ``|z| <= 2`` (NaN for none)."""
    return float(np.mean(np.abs(z) <= 2.0)) if np.size(z) else math.nan


def intervals(parts: list[Array], rng: np.random.Generator) -> dict[str, list[float]]:
    """95 % replicate intervals of the RMS and the 2u share of normalised errors (pooled)."""
    return {
        "rms_95": replicate_interval(parts, rms, rng),
        "coverage_k2_95": replicate_interval(parts, within_2u, rng),
    }


@dataclass(frozen=True)
class RunOptions:
    """How much each design is run: sessions, spheres a session, held-out locations, poses."""

    replicates: int
    spheres: int
    held_out_locations: int
    same_poses: bool = False


@dataclass
class Draws:
    """One design's raw draws, a list entry per session (so seeds pool by concatenation)."""

    errors: list[Array] = field(default_factory=list)  # (M, 3) each
    covs: list[Array] = field(default_factory=list)  # (M, 3, 3) each
    spheres: list[Array] = field(default_factory=list)  # (n, 3) each: error, u, across a wrap

    def __add__(self, other: Draws) -> Draws:
        return Draws(
            self.errors + other.errors, self.covs + other.covs, self.spheres + other.spheres
        )


def draw_design(d: Design, o: RunOptions, seed: int, folder: Path) -> Draws:
    """``o.replicates`` sessions of the design, each solved and checked (its own draws)."""
    pl = plan(d, o.held_out_locations)
    rng = np.random.default_rng(seed + d.seed)
    out = Draws()
    for r in range(o.replicates):
        cal = solve_replicate(d, pl, rng, folder, move=not o.same_poses)
        e, c = held_out_points(d, pl, cal, rng, move=not o.same_poses)
        out.errors.append(e)
        out.covs.append(c)
        out.spheres.append(np.array(sphere_errors(d, cal, rng, o.spheres)).reshape(-1, 3))
        print(
            f"  seed {seed}, {d.name}: replicate {r + 1}/{o.replicates}",
            file=sys.stderr,
            flush=True,
        )
    return out


def figures(draws: Draws, boot: np.random.Generator) -> dict[str, Any]:
    """Every figure of a set of sessions, each with its 95 % interval over the sessions."""
    errors, covs, spheres = draws.errors, draws.covs, draws.spheres
    z = [e / np.sqrt(np.diagonal(c, axis1=1, axis2=2)) for e, c in zip(errors, covs, strict=True)]
    sz = [s[:, 0] / s[:, 1] for s in spheres]
    flat = np.concatenate(sz)
    wraps = np.concatenate([s[:, 2] for s in spheres]) > 0
    worst = np.argsort(-np.abs(flat))[:5]
    clear = [s[s[:, 2] == 0, 0] / s[s[:, 2] == 0, 1] for s in spheres]
    return {
        "replicates": len(errors),
        "points": {
            **point_figures(np.vstack(errors), np.vstack(covs)),
            **intervals(z, boot),
            "per_axis_95": [intervals([v[:, i] for v in z], boot) for i in range(3)],
        },
        "spheres": {
            **summary(flat),
            **intervals(sz, boot),
            "mean_u_mm": float(np.mean(np.concatenate([s[:, 1] for s in spheres]))),
            "worst_e_over_u": [float(flat[i]) for i in worst],
            "worst_across_a_wrap": [bool(wraps[i]) for i in worst],
            "across_a_wrap": int(np.count_nonzero(wraps)),
        },
        "spheres_clear_of_wraps": {**summary(np.concatenate(clear)), **intervals(clear, boot)},
    }


def run_seeds(
    seeds: list[int], o: RunOptions, folder: Path
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Per seed and design the figures; then per design pooled over the seeds.

    One calibration is one draw, so a seed's 100 sessions know a coverage to
    ±2–3 %; pooled, the sessions of every seed are resampled whole together
    (each seed's "other" design is another true arm and plan: pooled over arms).
    """
    per_seed: list[dict[str, Any]] = []
    pooled: dict[str, Draws] = {}
    for seed in seeds:
        for d in designs(seed):
            t0 = time.perf_counter()
            draws = draw_design(d, o, seed, folder)
            pooled[d.name] = pooled.get(d.name, Draws()) + draws
            per_seed.append(
                {
                    "design": d.name,
                    "seed": seed,
                    "held_out_points_per_replicate": len(draws.errors[0]),
                    **figures(draws, np.random.default_rng(seed)),
                    "wall_s": time.perf_counter() - t0,
                }
            )
    boot = np.random.default_rng(seeds[0])
    return per_seed, [
        {"design": name, "seeds": seeds, **figures(draws, boot)} for name, draws in pooled.items()
    ]


def parse_seeds(text: str) -> list[int]:
    """``0,1,2`` as seeds; a clear error for anything else."""
    try:
        seeds = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--seeds: expected comma-separated integers like 0,1,2, got {text!r}"
        ) from None
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"--seeds: a seed is given twice in {text!r}")
    return seeds


def _cell(f: dict[str, Any], interval: bool) -> str:
    text = f"{f['rms']:.3f}, {100 * f['coverage_k2']:.1f} %"
    if interval:
        text += " [{:.1f}-{:.1f}]".format(*(100 * v for v in f["coverage_k2_95"]))
    return text


def table_rows(
    per_seed: list[dict[str, Any]], pooled: list[dict[str, Any]]
) -> list[tuple[str, ...]]:
    """One row a seed and design, then the pooled ones: RMS(e/u), share within 2u [95 %]."""
    rows = []
    for r in [*per_seed, *pooled]:
        p, s, c = r["points"], r["spheres"], r["spheres_clear_of_wraps"]
        who = f"seed {r['seed']}" if "seed" in r else "pooled " + ",".join(map(str, r["seeds"]))
        axes = [
            _cell(
                {
                    "rms": p["per_axis_rms"][i],
                    "coverage_k2": p["per_axis_coverage_k2"][i],
                    **p["per_axis_95"][i],
                },
                "seeds" in r,
            )
            for i in range(3)
        ]
        rows.append(
            (
                f"{who}, {r['design']} ({r['replicates']} sessions)",
                _cell(p, True),
                *axes,
                f"{100 * p['ellipsoid_coverage_95']:.1f} %",
                f"{s['n']} ({s['across_a_wrap']} wrap): " + _cell(s, True),
                f"{c['n']}: " + _cell(c, False),
            )
        )
    return rows


def grid(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> str:
    """Rows as aligned columns under ``header``."""
    w = [max(len(x[i]) for x in [header, *rows]) for i in range(len(header))]
    line = "  ".join
    return "\n".join(
        [line(h.ljust(n) for h, n in zip(header, w, strict=True)), "-" * (sum(w) + 2 * len(w))]
        + [line(v.ljust(n) for v, n in zip(x, w, strict=True)) for x in rows]
    )


TABLE_HEADER = (
    "seed, design",
    "points RMS(e/u), |e|<=2u [95 %]",
    "x",
    "y",
    "z",
    "ellipsoid",
    "spheres",
    "spheres clear of wraps",
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--replicates", type=int, default=20, help="sessions per design (20)")
    ap.add_argument("--spheres", type=int, default=10, help="spheres per replicate (10)")
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--seed", type=int, default=None, help="one seed (0)")
    which.add_argument(
        "--seeds",
        type=parse_seeds,
        default=None,
        metavar="S,S,...",
        help="several seeds, each run as --seed, then every figure pooled over them",
    )
    ap.add_argument(
        "--held-out-locations",
        type=int,
        default=12,
        metavar="N",
        help="random hole-pair locations held out beside the design's own (12)",
    )
    ap.add_argument(
        "--same-poses",
        action="store_true",
        help="every replicate at the plan's exact poses (their rounding mostly the same each time)",
    )
    args = ap.parse_args()
    seeds = args.seeds or [0 if args.seed is None else args.seed]
    o = RunOptions(args.replicates, args.spheres, args.held_out_locations, args.same_poses)
    with tempfile.TemporaryDirectory(prefix="idcmm-unc-") as tmp:
        per_seed, pooled = run_seeds(seeds, o, Path(tmp))
    out = {"benchmark": "uncertainty", "seeds": seeds, "designs": per_seed}
    if len(seeds) > 1:
        out["pooled_over_seeds"] = pooled
    print(json.dumps(out, indent=2))
    print()
    print("RMS(e/u), share with |e| <= 2u [its 95 % interval over the sessions drawn again]")
    print("target: RMS 0.8-1.25, 93-97 % (ellipsoid: the 3-D error in its 95.45 % ellipsoid)")
    print(grid(TABLE_HEADER, table_rows(per_seed, pooled if len(seeds) > 1 else [])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
