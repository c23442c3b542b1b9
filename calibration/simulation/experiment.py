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

from idcmm.calibration.files import write_calibration
from idcmm.calibration.fixture import PAPER_BOUNDS_MM, PAPER_HOLE_DISTANCE_MM, Placement, SpatPlace
from idcmm.calibration.model import N_JOINTS, KinematicModel
from idcmm.calibration.planning.articulations import plan_cone_seats
from idcmm.calibration.planning.design import make_plan
from idcmm.calibration.planning.placements import (
    plan_placements,
)
from idcmm.calibration.presets import load_preset
from idcmm.calibration.session import SessionWriter
from idcmm.calibration.simulation.virtual_arm import (
    CONTINUOUS_COUNTS_PER_REV,
    PAPER_NOISE_DEG,
    VirtualArm,
)

log = logging.getLogger(__name__)


#: Repeated measurements of one fixed placement in a training session (the paper's 16).
REPEATS = 16

__all__ = ["PRESET_FILES", "simulate_preset", "write_session"]


def _sample_stds(
    rng: np.random.Generator, m: int, samples: int, jitter_deg: float
) -> NDArray[np.float64]:
    """Standard deviations (m, 5) of ``samples`` readings jittering by ``jitter_deg``."""
    if samples < 2 or jitter_deg == 0:
        return np.zeros((m, N_JOINTS))
    draws = rng.normal(0.0, jitter_deg, (m, N_JOINTS, samples))
    return draws.std(axis=2, ddof=1)


# One keyword-only argument per field of the session format it writes.
def write_session(  # noqa: PLR0913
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
    counts_per_rev: Sequence[int] = CONTINUOUS_COUNTS_PER_REV,
) -> None:
    """Write an ``idcmm-session/1`` file: one location per placement, holes 0 and 1.

    ``joint_deg`` of each insertion is the given reading (the average over the
    still window); ``joint_std_deg`` is the given per-sample spread or, if
    not given, the spread of ``samples`` simulated readings jittering by
    :data:`PAPER_NOISE_DEG` (drawn from ``rng``). ``repeats`` = (r0, r1), each
    (K, 5), adds K repeat pairs (records of kind ``repeat``, location = the
    repetition index); ``spat`` adds the articulation readings (n, 5) of each
    cone-seat place (records of kind ``spat``). The header's ``meta`` gets
    the placements, the header the sensor's ``counts_per_rev`` (default: a
    continuous one, :data:`.virtual_arm.CONTINUOUS_COUNTS_PER_REV`).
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
        path,
        hole_distance_mm=hole_distance_mm,
        bounds_mm=bounds_mm,
        arm=arm,
        meta=head_meta,
        counts_per_rev=counts_per_rev,
    ) as writer:
        _write_pairs(writer, (a0, a1), (s0, s1), samples, validation=validation)
        if repeats is not None:
            k = r0.shape[0]
            stds = (
                _sample_stds(gen, k, samples, PAPER_NOISE_DEG),
                _sample_stds(gen, k, samples, PAPER_NOISE_DEG),
            )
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


# The experiment's design knobs, keyword-only with the paper's defaults, as the
# bench scripts and tests vary them one at a time.
def simulate_preset(  # noqa: PLR0913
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
    counts_per_rev: Sequence[int] | None = None,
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
    by default, the sensor continuous unless ``counts_per_rev`` rounds its
    readings (either is recorded in the header). Everything random comes from
    ``np.random.default_rng(seed)``, so the same seed writes the same files
    apart from their timestamps.
    Refuses to replace existing files unless ``overwrite``.
    """
    if preset != "paper":
        raise ValueError(f"unknown preset {preset!r}; available: paper")
    d = _Design.of(
        design, locations, validation, noise_deg, heights_mm, wrist_flip, places, held_out_places
    )
    out = Path(out_dir)
    paths = {role: out / name for role, name in PRESET_FILES.items()}
    existing = [p for p in paths.values() if p.exists()]
    if existing and not overwrite:
        raise FileExistsError(f"{existing[0]} already exists (pass overwrite=True to replace)")
    nominal = load_preset("paper-nominal")
    truth = load_preset("paper-true")
    rng = np.random.default_rng(seed)
    kw: dict[str, Any] = {
        "heights_mm": d.heights_mm,
        "wrist_flip": d.wrist_flip,
        "hole_distance_mm": truth.hole_distance_mm,
        "true_model": truth,
    }
    if d.guided:  # the guided flow's plan, with the arm whose readings must exist
        plan = make_plan(
            truth, locations=locations, validation=validation, seed=seed, heights_mm=d.heights_mm
        )
        train = [p.placement for p in plan.training]
        held_out = [p.placement for p in plan.validation]
    else:
        train = plan_placements(locations, rng, **kw)
        held_out = plan_placements(validation, rng, **kw)
    fixed = plan_placements(1, rng, **{**kw, "wrist_flip": False})[0]
    arm = VirtualArm(truth, noise_deg=d.noise_deg, counts_per_rev=counts_per_rev, rng=rng)
    q0, q1 = arm.insert(train)
    v0, v1 = arm.insert(held_out)
    r0, r1 = arm.insert([fixed] * REPEATS)
    seats = _cone_seats(truth, d, train, articulations, seed)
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
    write_calibration(nominal, paths["nominal"])
    write_calibration(truth, paths["truth"])
    settings = {
        "simulator": "idcmm.calibration.simulation.experiment",
        "preset": preset,
        "design": design,
        "seed": seed,
        "noise_deg": d.noise_deg,
        "heights_mm": list(d.heights_mm),
        "wrist_flip": d.wrist_flip,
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
            counts_per_rev=arm.recorded_counts_per_rev,
            **extra,
        )
    counts = (locations, validation, d.places, d.held_out_places)
    log.info("simulated %d + %d locations, %d + %d cone-seat places into %s", *counts, out)
    return paths


@dataclass(frozen=True)
class _Design:
    """A simulated experiment's choices: the design's defaults, overridden by the caller."""

    guided: bool
    noise_deg: float
    heights_mm: tuple[float, ...]
    wrist_flip: bool | Literal["alternate"]
    places: int
    held_out_places: int

    @classmethod
    def of(
        cls,
        design: str,
        locations: int,
        validation: int,
        noise_deg: float | None,
        heights_mm: Sequence[float] | None,
        wrist_flip: bool | Literal["alternate"] | None,
        places: int | None,
        held_out_places: int | None,
    ) -> _Design:
        if design not in DESIGNS:
            raise ValueError(f"unknown design {design!r}; available: {', '.join(DESIGNS)}")
        if locations < 1 or validation < 0:
            raise ValueError("`locations` must be at least 1 and `validation` non-negative")
        guided = design == "guided"
        default_heights = GUIDED_HEIGHTS_MM if guided else (30.0,)
        flip: bool | Literal["alternate"] = "alternate" if guided else False
        n_places = (4 if guided else 0) if places is None else int(places)
        n_held = (3 if guided else 0) if held_out_places is None else int(held_out_places)
        if n_places < 0 or n_held < 0:
            raise ValueError("`places` and `held_out_places` must be non-negative")
        return cls(
            guided=guided,
            noise_deg=PAPER_NOISE_DEG if noise_deg is None else float(noise_deg),
            heights_mm=default_heights
            if heights_mm is None
            else tuple(float(h) for h in heights_mm),
            wrist_flip=flip if wrist_flip is None else wrist_flip,
            places=n_places,
            held_out_places=n_held,
        )


def _cone_seats(
    truth: KinematicModel,
    d: _Design,
    train: Sequence[Placement],
    articulations: int,
    seed: int,
) -> dict[str, tuple[SpatPlace, ...]]:
    """The training and held-out cone-seat places, planned with the true arm."""
    seats: dict[str, tuple[SpatPlace, ...]] = {}
    for role, n, offset, heights in (
        ("train", d.places, 0, d.heights_mm),
        ("validate", d.held_out_places, 7, GUIDED_HELD_OUT_HEIGHTS_MM),
    ):
        seats[role] = tuple(
            plan_cone_seats(
                truth,
                places=n,
                articulations=articulations,
                seed=seed + offset,
                heights_mm=heights,
                hole_placements=list(train),
            )
            if n
            else ()
        )
    return seats
