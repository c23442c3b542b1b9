"""The arm simulator: a virtual arm and fixture that produce calibration sessions.

The paper's experiment, in software: a *true* arm (a :class:`KinematicModel`,
the paper's Table 2 by default) and the two-hole cuboid placed at random
planar positions and orientations on a horizontal plate in front of the arm,
the stylus vertical. For each hole the inverse kinematics (:mod:`.ik`) finds
the true joint angles γ that seat the stylus tip in the hole with the stylus
along the hole axis (elbow up, the requested wrist posture); the sensors then
report θ with f·θ + e ≡ γ (Eq. 11 inverted, θ in [0, 360)), plus Gaussian
noise and optional encoder quantisation. Sessions go to disk through
:class:`.session.SessionWriter`, so a simulated session is byte-for-byte the
kind of file a technician's session is.

The workspace: the holes sit on plates ``height_mm`` above the base frame's
origin with the stylus pointing straight down (z6 runs from the wrist to the
tip, so a stylus entering a hole from above has z6 = (0, 0, −1)). On the
paper's arm every such target from 100 to 500 mm out converges; the stylus
lines up with the forearm (a wrist singularity, where joint 4 is undefined)
about 200 mm out at 30 mm height and 120 mm out at 80 mm, and the arm is
nearly stretched beyond 450 mm, so the holes lie :data:`RADIUS_RANGE_MM` from
the base axis (at 30 mm the stylus then bends 5–40° off the forearm) and
within :data:`AZIMUTH_RANGE_DEG` in front of the arm. There the nominal model
misses the hole distance by about 0.2 mm, as the paper's notes lead one to
expect.

Readings wrap at 0/360, and with f ≠ 1 a reading that crosses the wrap
changes γ by 360·(f − 1): the planner redraws a placement whose readings come
within :data:`WRAP_MARGIN_DEG` of a wrap (see :func:`.ik.wrap_clearance`) or
whose two holes lie on different sides of one.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .ik import readings_from_gamma, solve_branch, tangent_basis, within_reach, wrap_clearance
from .joint_sources import DemoArm, VirtualOperator
from .model import N_JOINTS, KinematicModel, load_preset
from .session import SessionWriter

log = logging.getLogger(__name__)

#: Per-insertion joint-reading noise of the paper preset (degrees, Gaussian, every joint):
#: the true model's mean validation hole-distance error comes out ≈ 0.03 mm.
PAPER_NOISE_DEG = 0.004

#: Where the fixture's holes may lie: distance from the base axis (mm) …
RADIUS_RANGE_MM = (220.0, 400.0)
#: … and direction around it (deg from the base frame's x axis).
AZIMUTH_RANGE_DEG = (-60.0, 60.0)
#: Planned poses keep every noise-free reading this far from its wrap at 0/360 (deg).
WRAP_MARGIN_DEG = 0.25
#: The paper's fixture: hole distance D and the bounds the solver keeps it in (mm).
PAPER_HOLE_DISTANCE_MM = 40.05
PAPER_BOUNDS_MM = (39.80, 40.20)
#: Repeated measurements of one fixed placement in a training session (the paper's 16).
REPEATS = 16
#: The stylus pointing straight down, into a hole in a horizontal plate.
DOWN = np.array([0.0, 0.0, -1.0])

__all__ = [
    "AZIMUTH_RANGE_DEG",
    "PAPER_NOISE_DEG",
    "RADIUS_RANGE_MM",
    "DemoArm",
    "Placement",
    "VirtualArm",
    "VirtualOperator",
    "hole_distance_errors",
    "plan_placements",
    "simulate_preset",
    "write_session",
]


@dataclass(frozen=True, eq=False)
class Placement:
    """One placement of the two-hole cuboid, in the arm's base frame.

    Compared by identity (its fields are arrays); compare ``to_json()`` for values.

    ``holes_mm`` (2, 3): where the stylus tip sits in hole 0 and hole 1,
    ``hole_distance_mm`` apart; ``axis`` (3,): the unit stylus axis z6 when
    inserted (both holes are parallel); ``yaw_deg``: the direction from hole 0
    to hole 1 about the vertical; ``wrist_flipped``: the posture the operator
    uses for it.
    """

    holes_mm: NDArray[np.float64]
    axis: NDArray[np.float64]
    yaw_deg: float
    height_mm: float
    wrist_flipped: bool

    def to_json(self) -> dict[str, Any]:
        """A plain description for a session header's ``meta``."""
        return {
            "holes_mm": self.holes_mm.tolist(),
            "axis": self.axis.tolist(),
            "yaw_deg": self.yaw_deg,
            "height_mm": self.height_mm,
            "wrist_flipped": self.wrist_flipped,
        }


def _flip_plan(n: int, wrist_flip: bool | Literal["alternate"]) -> NDArray[np.bool_]:
    if wrist_flip == "alternate":
        return np.arange(n) % 2 == 1
    if isinstance(wrist_flip, bool | np.bool_):
        return np.full(n, bool(wrist_flip))
    raise ValueError(f"`wrist_flip` must be True, False or 'alternate', got {wrist_flip!r}")


def _half_span(yaw_deg: NDArray[np.float64], hole_distance_mm: float) -> NDArray[np.float64]:
    """Vectors (N, 3) from the cuboid's centre to hole 1 (hole 0 lies opposite)."""
    y = np.deg2rad(yaw_deg)
    return 0.5 * hole_distance_mm * np.stack((np.cos(y), np.sin(y), np.zeros_like(y)), axis=1)


def plan_placements(
    n: int,
    rng: np.random.Generator,
    *,
    heights_mm: Sequence[float] = (30.0,),
    wrist_flip: bool | Literal["alternate"] = False,
    hole_distance_mm: float = PAPER_HOLE_DISTANCE_MM,
    true_model: KinematicModel | None = None,
    radius_mm: tuple[float, float] = RADIUS_RANGE_MM,
    azimuth_deg: tuple[float, float] = AZIMUTH_RANGE_DEG,
) -> list[Placement]:
    """``n`` random placements of the cuboid, each reachable in its wrist posture.

    The cuboid's centre is uniform over the plate's annular sector (shrunk by
    half the hole distance, so both holes lie inside), its yaw uniform over a
    full turn; placement ``i`` sits on plate ``heights_mm[i % len]`` and uses
    the flipped wrist if ``wrist_flip`` is True, or for odd ``i`` if it is
    ``"alternate"``. Candidates that the true arm cannot reach in that posture,
    or only with a reading near a wrap or with the two holes across one, are
    drawn again.
    """
    if n < 0:
        raise ValueError(f"`n` must be non-negative, got {n}")
    heights = [float(h) for h in heights_mm]
    if not heights:
        raise ValueError("`heights_mm` must name at least one plate height")
    if hole_distance_mm <= 0:
        raise ValueError(f"`hole_distance_mm` must be positive, got {hole_distance_mm}")
    r_lo, r_hi = radius_mm[0] + hole_distance_mm / 2, radius_mm[1] - hole_distance_mm / 2
    if not 0 <= r_lo < r_hi:
        raise ValueError(f"`radius_mm` {radius_mm} leaves no room for the cuboid")
    model = true_model if true_model is not None else load_preset("paper-true")
    flips = _flip_plan(n, wrist_flip)
    height = np.array([heights[i % len(heights)] for i in range(n)])
    centres = np.zeros((n, 3))
    yaw = np.zeros(n)
    todo = np.arange(n)
    barren = 0  # rounds in a row that placed nothing: the region is out of reach
    for _ in range(50):
        if todo.size == 0:
            break
        m = todo.size
        r = np.sqrt(rng.uniform(r_lo**2, r_hi**2, m))  # uniform over the area
        az = np.deg2rad(rng.uniform(*azimuth_deg, m))
        yw = rng.uniform(0.0, 360.0, m)
        c = np.stack((r * np.cos(az), r * np.sin(az), height[todo]), axis=1)
        half = _half_span(yw, hole_distance_mm)
        points = np.concatenate((c - half, c + half))
        fl = np.concatenate((flips[todo], flips[todo]))
        axes = np.broadcast_to(DOWN, points.shape)
        ok = within_reach(model, points, axes)
        ok[:m] &= ok[m:]
        ok[m:] = ok[:m]
        gamma = np.zeros((2 * m, N_JOINTS))
        if ok.any():
            tried = np.nonzero(ok)[0]
            g, solved, _ = solve_branch(model, points[tried], axes[tried], fl[tried])
            gamma[tried] = g
            ok[tried] = solved
        ok &= wrap_clearance(model, gamma) > WRAP_MARGIN_DEG
        # Both holes on one side of every reading's wrap: a pair that straddles
        # it would differ by 360·(f − 1) in γ, not by the fixture.
        theta = np.full(gamma.shape, np.nan)
        theta[ok] = readings_from_gamma(model, gamma[ok])
        good = ok[:m] & ok[m:] & np.all(np.abs(theta[:m] - theta[m:]) < 180.0, axis=1)
        centres[todo[good]] = c[good]
        yaw[todo[good]] = yw[good]
        todo = todo[~good]
        barren = 0 if good.any() else barren + 1
        if barren >= 5:
            break
    if todo.size:
        raise ValueError(
            f"could not place the cuboid reachably for placements {todo.tolist()[:10]}: "
            "check `radius_mm`, `azimuth_deg` and `heights_mm` against the arm"
        )
    half = _half_span(yaw, hole_distance_mm)
    out = []
    for i in range(n):
        holes = np.stack((centres[i] - half[i], centres[i] + half[i]))
        holes.setflags(write=False)
        axis = DOWN.copy()
        axis.setflags(write=False)
        out.append(Placement(holes, axis, float(yaw[i]), float(height[i]), bool(flips[i])))
    return out


class VirtualArm:
    """A true arm with noisy, optionally quantised sensors.

    ``noise_deg`` is the standard deviation of the Gaussian error of each
    joint reading of an insertion (seating of the stylus plus the sensor);
    ``counts_per_rev`` quantises readings to encoder counts as the arm would.
    """

    def __init__(
        self,
        true_model: KinematicModel,
        *,
        noise_deg: float = PAPER_NOISE_DEG,
        counts_per_rev: Sequence[int] | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        if not noise_deg >= 0:
            raise ValueError(f"`noise_deg` must be non-negative, got {noise_deg}")
        if counts_per_rev is not None:
            if len(counts_per_rev) != N_JOINTS or any(int(c) <= 0 for c in counts_per_rev):
                raise ValueError(f"`counts_per_rev` must be {N_JOINTS} positive integers")
            self.counts_per_rev: NDArray[np.float64] | None = np.array(counts_per_rev, float)
        else:
            self.counts_per_rev = None
        self.model = true_model
        self.noise_deg = float(noise_deg)
        self.rng = rng if rng is not None else np.random.default_rng()

    def solve_ik(
        self,
        points_mm: ArrayLike,
        axes: ArrayLike,
        *,
        wrist_flipped: ArrayLike | bool = False,
        seed_gamma_deg: ArrayLike | None = None,
    ) -> NDArray[np.float64]:
        """True joint angles γ (N, 5), deg in [-180, 180), seating the tip at each point.

        The stylus lies along each axis (``axes`` (N, 3) or (3,)), the elbow up,
        the wrist as ``wrist_flipped`` asks. Raises ``ValueError`` naming the
        rows that did not converge or landed on another branch.
        """
        p = np.atleast_2d(np.asarray(points_mm, dtype=np.float64))
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"`points_mm` must have shape (N, 3) or (3,), got {p.shape}")
        a = np.broadcast_to(np.atleast_2d(np.asarray(axes, dtype=np.float64)), p.shape)
        norms = np.linalg.norm(a, axis=1)
        if not np.all(norms > 0):
            raise ValueError("every entry of `axes` must be a non-zero vector")
        fl = np.broadcast_to(np.asarray(wrist_flipped, dtype=bool), (p.shape[0],))
        gamma, ok, reasons = solve_branch(self.model, p, a / norms[:, None], fl, seed_gamma_deg)
        if not ok.all():
            bad = [f"row {i} ({reasons[i]})" for i in np.nonzero(~ok)[0][:10]]
            raise ValueError(
                f"unreachable with the stylus along the axis: {', '.join(bad)}"
                f"{' ...' if (~ok).sum() > 10 else ''}"
            )
        return gamma

    def readings(self, gamma_deg: ArrayLike, *, noise: bool = True) -> NDArray[np.float64]:
        """Sensor readings θ (N, 5) in [0, 360) for true joint angles γ (deg).

        The inverse of Eq. 11 (:func:`.ik.readings_from_gamma`), plus Gaussian
        noise of ``noise_deg`` if ``noise``, then rounded to whole encoder
        counts if the arm has ``counts_per_rev``.
        """
        theta = readings_from_gamma(self.model, gamma_deg)
        if noise and self.noise_deg > 0:
            theta = theta + self.rng.normal(0.0, self.noise_deg, theta.shape)
        if self.counts_per_rev is not None:
            step = 360.0 / self.counts_per_rev
            theta = np.round(theta / step) * step
        return np.mod(theta, 360.0)

    def insert(
        self, placements: Sequence[Placement], *, noise: bool = True
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Readings (q0, q1), each (M, 5), with the stylus in hole 0 and in hole 1 of each."""
        m = len(placements)
        if m == 0:
            return np.zeros((0, N_JOINTS)), np.zeros((0, N_JOINTS))
        holes = np.concatenate(
            (
                np.stack([p.holes_mm[0] for p in placements]),
                np.stack([p.holes_mm[1] for p in placements]),
            )
        )
        axes = np.concatenate([np.stack([p.axis for p in placements])] * 2)
        flips = np.array([p.wrist_flipped for p in placements] * 2)
        q = self.readings(self.solve_ik(holes, axes, wrist_flipped=flips), noise=noise)
        return q[:m], q[m:]

    def articulations(
        self,
        point_mm: ArrayLike,
        n: int,
        *,
        max_tilt_deg: float = 30.0,
        wrist_flip: bool | Literal["alternate"] = "alternate",
        noise: bool = True,
    ) -> NDArray[np.float64]:
        """Readings (n, 5) of ``n`` different poses with the tip at one point.

        The single-point articulation test: the tip rests in a conical seat
        and the operator swings the arm around it. The stylus axis takes ``n``
        directions spread over a cone of half-angle ``max_tilt_deg`` about the
        vertical (pointing down, golden-angle spiral), alternately with the
        wrist flipped if asked (where a direction has no pose in the asked
        posture it takes the other), so the poses differ in every joint.
        """
        if n < 1:
            raise ValueError(f"`n` must be at least 1, got {n}")
        if not 0 <= max_tilt_deg < 90:
            raise ValueError(f"`max_tilt_deg` must lie in [0, 90), got {max_tilt_deg}")
        p = np.asarray(point_mm, dtype=np.float64).reshape(3)
        k = np.arange(n)
        tilt = np.deg2rad(max_tilt_deg) * np.sqrt((k + 0.5) / n)
        turn = k * np.pi * (3.0 - np.sqrt(5.0))
        u, v = tangent_basis(DOWN[np.newaxis, :])
        points = np.broadcast_to(p, (n, 3))
        flips = _flip_plan(n, wrist_flip)
        gamma = np.zeros((n, N_JOINTS))
        todo = k
        for _ in range(8):
            c, s = np.cos(turn[todo])[:, None], np.sin(turn[todo])[:, None]
            axes = np.cos(tilt[todo])[:, None] * DOWN + np.sin(tilt[todo])[:, None] * (
                c * u + s * v
            )
            g, ok, reasons = solve_branch(self.model, points[todo], axes, flips[todo])
            # Tilted sideways, joint 4 sits near ±90° and the two wrist postures
            # are hard to tell apart: a converged pose in the other serves as well.
            ok |= np.array([r == "other wrist branch" for r in reasons], dtype=bool)
            ok &= wrap_clearance(self.model, g) > WRAP_MARGIN_DEG
            gamma[todo[ok]] = g[ok]
            todo = todo[~ok]
            if todo.size == 0:
                return self.readings(gamma, noise=noise)
            turn[todo] += 0.3  # try a direction a little further round the cone
        raise ValueError(
            f"cannot articulate about {p.tolist()} mm within {max_tilt_deg}° of vertical "
            f"(poses {todo.tolist()[:10]} unreachable or at a reading's wrap)"
        )


def hole_distance_errors(
    model: KinematicModel, q0: ArrayLike, q1: ArrayLike, hole_distance_mm: float | None = None
) -> NDArray[np.float64]:
    """|D − |p⁰ − p¹|| (M,) in mm: how far the model's two hole positions miss D."""
    p0, _ = model.tip_and_axis(q0)
    p1, _ = model.tip_and_axis(q1)
    d = model.hole_distance_mm if hole_distance_mm is None else hole_distance_mm
    return np.abs(d - np.linalg.norm(p0 - p1, axis=1))


def _sample_stds(
    rng: np.random.Generator, m: int, samples: int, jitter_deg: float
) -> NDArray[np.float64]:
    """Standard deviations (m, 5) of ``samples`` readings jittering by ``jitter_deg``."""
    if samples < 2 or jitter_deg == 0:
        return np.zeros((m, N_JOINTS))
    draws = rng.normal(0.0, jitter_deg, (m, N_JOINTS, samples))
    return draws.std(axis=2, ddof=1)


def write_session(
    path: str | Path,
    placements: Sequence[Placement],
    q0: ArrayLike,
    q1: ArrayLike,
    *,
    hole_distance_mm: float = PAPER_HOLE_DISTANCE_MM,
    bounds_mm: tuple[float, float] = PAPER_BOUNDS_MM,
    arm: dict[str, Any] | None = None,
    meta: dict[str, Any] | None = None,
    validation: bool = False,
    repeats: tuple[ArrayLike, ArrayLike] | None = None,
    samples: int = 40,
    joint_std_deg: tuple[ArrayLike, ArrayLike] | None = None,
    rng: np.random.Generator | None = None,
    spat: Mapping[int, ArrayLike] | None = None,
) -> None:
    """Write an ``idcmm-session/1`` file: one location per placement, holes 0 and 1.

    ``joint_deg`` of each insertion is the given reading (the average over the
    still window); ``joint_std_deg`` is the given per-sample spread or, if
    not given, the spread of ``samples`` simulated readings jittering by
    :data:`PAPER_NOISE_DEG` (drawn from ``rng``). ``repeats`` = (r0, r1), each
    (K, 5), adds K repeat pairs (records of kind ``repeat``, location = the
    repetition index); ``spat`` adds the articulation readings (n, 5) of each
    cone-seat place (records of kind ``spat``). The header's ``meta`` gets
    the placements.
    Refuses to overwrite an existing file (``FileExistsError``).
    """
    a0 = np.atleast_2d(np.asarray(q0, dtype=np.float64))
    a1 = np.atleast_2d(np.asarray(q1, dtype=np.float64))
    m = len(placements)
    if a0.shape != (m, N_JOINTS) or a1.shape != (m, N_JOINTS):
        raise ValueError(
            f"`q0` and `q1` must have shape ({m}, {N_JOINTS}) for {m} placements, "
            f"got {a0.shape} and {a1.shape}"
        )
    if repeats is not None:
        r0 = np.atleast_2d(np.asarray(repeats[0], dtype=np.float64))
        r1 = np.atleast_2d(np.asarray(repeats[1], dtype=np.float64))
        if r0.shape != r1.shape or r0.shape[1:] != (N_JOINTS,):
            raise ValueError(f"`repeats` must be two arrays (K, {N_JOINTS}) of one shape")
    gen = rng if rng is not None else np.random.default_rng(0)
    if joint_std_deg is None:
        s0, s1 = (_sample_stds(gen, m, samples, PAPER_NOISE_DEG) for _ in range(2))
    else:
        s0, s1 = (np.broadcast_to(np.asarray(s, float), (m, N_JOINTS)) for s in joint_std_deg)
    head_meta = dict(meta or {})
    head_meta.setdefault("placements", [p.to_json() for p in placements])
    with SessionWriter.create(
        path, hole_distance_mm=hole_distance_mm, bounds_mm=bounds_mm, arm=arm, meta=head_meta
    ) as writer:
        _write_pairs(writer, (a0, a1), (s0, s1), samples, validation=validation)
        if repeats is not None:
            k = r0.shape[0]
            stds = tuple(_sample_stds(gen, k, samples, PAPER_NOISE_DEG) for _ in range(2))
            _write_pairs(writer, (r0, r1), stds, samples, kind="repeat")
        for place, readings in sorted((spat or {}).items()):
            q = np.atleast_2d(np.asarray(readings, dtype=np.float64))
            stds_a = _sample_stds(gen, q.shape[0], samples, PAPER_NOISE_DEG)
            for k in range(q.shape[0]):
                writer.spat(
                    place=int(place),
                    articulation=k,
                    joint_deg=q[k],
                    joint_std_deg=stds_a[k],
                    samples=samples,
                )


def _write_pairs(
    writer: SessionWriter,
    readings: tuple[NDArray[np.float64], NDArray[np.float64]],
    stds: tuple[NDArray[np.float64], NDArray[np.float64]],
    samples: int,
    **kind: Any,
) -> None:
    """Records for holes 0 and 1 of locations 0…M−1, in that order."""
    for j in range(readings[0].shape[0]):
        for hole in (0, 1):
            writer.insertion(
                location=j,
                hole=hole,
                joint_deg=readings[hole][j],
                joint_std_deg=stds[hole][j],
                samples=samples,
                **kind,
            )


#: File names :func:`simulate_preset` writes, by role.
PRESET_FILES = {
    "nominal": "nominal.json",
    "truth": "truth.json",
    "train": "train.jsonl",
    "validate": "validate.jsonl",
}


#: Simulated designs: the guided flow's (the default of ``idcmmd calibrate simulate``)
#: and the paper's one-plate experiment.
DESIGNS: tuple[str, ...] = ("guided", "paper")
#: The guided design: plate and spacer-block heights (mm), cone-seat places for
#: training (4 × 8 as the guided flow) and held-out places at other heights.
GUIDED_HEIGHTS_MM: tuple[float, ...] = (30.0, 80.0)
GUIDED_HELD_OUT_HEIGHTS_MM: tuple[float, ...] = (55.0, 110.0, 30.0)


def simulate_preset(
    out_dir: str | Path,
    *,
    preset: str = "paper",
    design: str = "paper",
    seed: int = 0,
    locations: int = 45,
    validation: int = 15,
    noise_deg: float | None = None,
    heights_mm: Sequence[float] | None = None,
    wrist_flip: bool | Literal["alternate"] | None = None,
    places: int | None = None,
    held_out_places: int | None = None,
    articulations: int = 8,
    overwrite: bool = False,
) -> dict[str, Path]:
    """Simulate a calibration experiment into ``out_dir``; returns the paths by role.

    Writes ``nominal.json`` (Table 1), ``truth.json`` (Table 2, the simulated
    arm), ``train.jsonl`` (``locations`` placements plus :data:`REPEATS`
    repeat pairs of one fixed placement, and ``places`` cone-seat places of
    ``articulations`` each) and ``validate.jsonl`` (``validation`` placements
    marked as validation, and ``held_out_places`` cone-seat places).
    ``design="paper"`` follows the paper: one plate 30 mm up, one wrist
    posture, no cone seat. ``design="guided"`` is the guided flow's: the
    locations of :func:`.plan.make_plan` (chosen for conditioning; planned
    with the true arm, so that every reading exists, whereas at the bench
    the nominal plans) on :data:`GUIDED_HEIGHTS_MM`, the wrist turned over at every
    other location,
    4 cone-seat places planned by :func:`.plan.plan_cone_seats` and 3
    held-out ones at :data:`GUIDED_HELD_OUT_HEIGHTS_MM`. The keyword
    arguments override the design's choices. Noise :data:`PAPER_NOISE_DEG`
    by default. Everything random comes from ``np.random.default_rng(seed)``,
    so the same seed writes the same files apart from their timestamps.
    Refuses to replace existing files unless ``overwrite``.
    """
    from .plan import make_plan, plan_cone_seats

    if preset != "paper":
        raise ValueError(f"unknown preset {preset!r}; available: paper")
    if design not in DESIGNS:
        raise ValueError(f"unknown design {design!r}; available: {', '.join(DESIGNS)}")
    if locations < 1 or validation < 0:
        raise ValueError("`locations` must be at least 1 and `validation` non-negative")
    guided = design == "guided"
    noise = PAPER_NOISE_DEG if noise_deg is None else float(noise_deg)
    default_heights = GUIDED_HEIGHTS_MM if guided else (30.0,)
    heights = default_heights if heights_mm is None else tuple(float(h) for h in heights_mm)
    flip: bool | Literal["alternate"] = (
        ("alternate" if guided else False) if wrist_flip is None else wrist_flip
    )
    n_places = (4 if guided else 0) if places is None else int(places)
    n_held = (3 if guided else 0) if held_out_places is None else int(held_out_places)
    if n_places < 0 or n_held < 0:
        raise ValueError("`places` and `held_out_places` must be non-negative")
    out = Path(out_dir)
    paths = {role: out / name for role, name in PRESET_FILES.items()}
    existing = [p for p in paths.values() if p.exists()]
    if existing and not overwrite:
        raise FileExistsError(f"{existing[0]} already exists (pass overwrite=True to replace)")
    nominal = load_preset("paper-nominal")
    truth = load_preset("paper-true")
    rng = np.random.default_rng(seed)
    kw: dict[str, Any] = {
        "heights_mm": heights,
        "wrist_flip": flip,
        "hole_distance_mm": truth.hole_distance_mm,
        "true_model": truth,
    }
    if guided:  # the guided flow's plan, with the arm whose readings must exist
        plan = make_plan(
            truth, locations=locations, validation=validation, seed=seed, heights_mm=heights
        )
        train = [p.placement for p in plan.training]
        held_out = [p.placement for p in plan.validation]
    else:
        train = plan_placements(locations, rng, **kw)
        held_out = plan_placements(validation, rng, **kw)
    fixed = plan_placements(1, rng, **{**kw, "wrist_flip": False})[0]
    arm = VirtualArm(truth, noise_deg=noise, rng=rng)
    q0, q1 = arm.insert(train)
    v0, v1 = arm.insert(held_out)
    r0, r1 = arm.insert([fixed] * REPEATS)
    seats = {
        role: plan_cone_seats(
            truth,
            places=n,
            articulations=articulations,
            seed=seed + offset,
            heights_mm=hs,
            hole_placements=train,
        )
        if n
        else ()
        for role, n, offset, hs in (
            ("train", n_places, 0, heights),
            ("validate", n_held, 7, GUIDED_HELD_OUT_HEIGHTS_MM),
        )
    }
    spat = {
        role: {
            k: arm.readings(np.array([a.gamma_deg for a in p.articulations]))
            for k, p in enumerate(places_)
        }
        for role, places_ in seats.items()
    }
    out.mkdir(parents=True, exist_ok=True)
    for p in existing:
        os.unlink(p)
    nominal.save(paths["nominal"])
    truth.save(paths["truth"])
    settings = {
        "simulator": "idcmm.calibration.simulate",
        "preset": preset,
        "design": design,
        "seed": seed,
        "noise_deg": noise,
        "heights_mm": list(heights),
        "wrist_flip": flip,
        "true_model_digest": truth.digest(),
    }
    arm_id = {"product": "simulated", "model": "paper-true"}
    for role, placements, pair, extra in (
        ("train", train, (q0, q1), {"repeats": (r0, r1)}),
        ("validate", held_out, (v0, v1), {"validation": True}),
    ):
        meta = {**settings, "cone_seats": [p.to_json() for p in seats[role]]}
        if role == "train":
            meta["repeat_placement"] = fixed.to_json()
        write_session(
            paths[role],
            placements,
            *pair,
            hole_distance_mm=truth.hole_distance_mm,
            arm=arm_id,
            meta=meta,
            rng=rng,
            spat=spat[role],
            **extra,
        )
    log.info(
        "simulated %d training and %d validation locations, %d + %d cone-seat places into %s",
        locations,
        validation,
        n_places,
        n_held,
        out,
    )
    return paths
