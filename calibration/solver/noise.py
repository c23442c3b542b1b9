"""The physical noise model: what scatters a reading, joint by joint and at the seat.

A reading's error has three parts (DESIGN.md, "Measurement errors"):

* **resolution** — each joint's encoder rounds to whole counts: a uniform
  error of one count ``q = 360° / counts_per_rev``, standard deviation
  ``q / √12``. The counts come from the session header (the arm's own
  figures); a session that does not record them gets a 3DX's
  (:data:`THREEDX_COUNTS_PER_REV`) and a warning.
* **repeatability** — how far a joint's reading scatters when the operator
  takes the same pose again, before the encoder rounds it (σ). Measured by
  the session's repeat records (one fixture placement measured again and
  again) with a robust estimator (:func:`repeatability_from_repeats`): a
  repeat far from the others (a ball not seated) is left out first, the rest
  give each joint's pooled variance, whose expectation under rounding
  (:func:`rounded_spread`: about qσ/√π while most repeats stay in one count,
  σ² + q²/12 once σ passes about q/2) is inverted for σ. A reading's variance
  is then q²/12 + σ², the rounding counted once. Never taken from a
  solve's residuals while they may still hold gross errors; a session without
  repeats leaves it to the robust solve (:mod:`.robust`), which estimates one
  figure from what remains after its exclusions.
* **seating** — the ball's mechanical scatter in a hole and in the cone
  seat, in mm at the tip. The repeats of one pose cannot tell it from a
  joint's repeatability (both move that pose's readings; the model gives the
  repeats to the joints, which carries them to every pose through the arm's
  Jacobian), so the seating is the documented default
  (:data:`DEFAULT_SEATING_HOLE_MM`, :data:`DEFAULT_SEATING_CONE_MM`) unless a
  caller measured it.

Every weight of the solve follows from this one model: a hole pair's five
terms have the covariance ``G Σ Gᵀ`` (``G`` their derivatives by the pair's
ten readings, ``Σ`` the joints' variances) plus the two balls' seating on the
distance; an articulation's tip has ``P Σ Pᵀ`` plus the cone's seating
(:meth:`NoiseModel.hole_covariance`, :meth:`NoiseModel.tip_covariance`).
:func:`budget` splits those into each part's share per joint and per term.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import brentq
from scipy.special import ndtr

from idcmm.calibration.model import N_JOINTS

if TYPE_CHECKING:
    from idcmm.calibration.session import Session

#: A MicroScribe 3DX's encoders (counts per revolution, joints 1–5): what a session
#: that does not record its arm's counts is assumed to have been read with.
THREEDX_COUNTS_PER_REV: tuple[int, ...] = (16384, 16384, 8192, 4096, 4096)
#: Scatter of a ground stylus ball re-seated in a drilled hole of the cuboid, per axis
#: (mm): a few micrometres, far below what the joints add at the tip (≈ 0.02–0.05 mm).
DEFAULT_SEATING_HOLE_MM = 0.003
#: The same for the ball in the conical seat (mm, per axis).
DEFAULT_SEATING_CONE_MM = 0.003
#: A repeat further than this many robust standard deviations from its group's median,
#: on any joint, is a gross error (a ball not seated), not repeatability.
REPEAT_OUTLIER_SIGMA = 7.0
#: Repeats a group needs before one can be told a gross error: with fewer, a chance
#: cluster of the others makes any honest one look far off.
REPEAT_OUTLIER_MIN = 6
#: 1 / Φ⁻¹(3/4): turns a median absolute deviation into a Gaussian standard deviation.
MAD_TO_SD = 1.482602218505602
#: Where each part came from when nothing measured it (for reports).
DEFAULT_SEATING_SOURCE = "documented default (repeats cannot tell it from the joints')"


def count_deg(counts_per_rev: Sequence[int]) -> NDArray[np.float64]:
    """One encoder count of each joint, in degrees."""
    return 360.0 / np.asarray(counts_per_rev, dtype=np.float64)


def resolution_deg(counts_per_rev: Sequence[int]) -> tuple[float, ...]:
    """Each joint's rounding error: standard deviation ``q / √12``, ``q = 360° / counts``."""
    return tuple(float(v) for v in count_deg(counts_per_rev) / math.sqrt(12.0))


def robust_scale(values: ArrayLike, *, center: float | None = None) -> float:
    """``1.4826 · median |v − m|`` (``m`` the median unless ``center`` is given).

    A standard deviation (for Gaussian data) that a minority of gross errors
    cannot move.
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        return 0.0
    m = float(np.median(v)) if center is None else float(center)
    return MAD_TO_SD * float(np.median(np.abs(v - m)))


def _wrapped(delta: NDArray[np.float64]) -> NDArray[np.float64]:
    """Angle differences (deg) brought into [−180, 180): readings wrap at 0/360."""
    return np.mod(delta + 180.0, 360.0) - 180.0


# ------------------------------------------------------------------ rounded repeats
#: Harmonics of the rounding's sawtooth are summed while ``exp(−4π²k²σ²/q²)`` exceeds
#: ``exp(−SERIES_EXP)``; the rest of ``Σ 1/k²`` is added in closed form.
SERIES_EXP = 50.0
#: Points across one count at which the moments of rounded repeats are averaged.
COUNT_GRID = 128


def _harmonics(s: float) -> NDArray[np.float64]:
    """k = 1…K (at least 50), far enough that ``exp(−4π²k²s²)`` is negligible beyond.

    ``s`` = σ/q > 0; past K the closed-form tail of ``Σ 1/k²`` is good to ~1/(30K⁵).
    """
    k_max = max(math.ceil(math.sqrt(SERIES_EXP) / (2.0 * math.pi * s)), 50)
    return np.arange(1, min(k_max, 10_000_000) + 1, dtype=np.float64)


def rounded_spread(sigma_deg: float, q_deg: float) -> float:
    """Expected variance (deg²) among repeats of one pose read in counts of ``q_deg``.

    Each repeat reads ``q · round((θ + e) / q)``, ``e ~ N(0, σ²)``; averaged over
    where ``θ`` falls within a count this is ``σ² + q²/12 − B``, ``B`` the mean
    square of the mean reading's rounding bias (the sawtooth's harmonics, each
    damped by the Gaussian): ``B = Σ_k q²/(2π²k²) · exp(−4π²k²σ²/q²)``. It
    rises from 0 at σ = 0 (about ``qσ/√π`` while σ ≪ q: most repeats stay in
    one count) to Sheppard's ``σ² + q²/12`` once σ passes about q/2 (B → 0).
    """
    if sigma_deg <= 0.0:
        return 0.0
    s = sigma_deg / q_deg
    k = _harmonics(s)
    total = float(np.sum(-np.expm1(-4.0 * math.pi**2 * s * s * k * k) / (k * k)))
    big = float(k[-1])
    total += 1.0 / big - 1.0 / (2.0 * big**2) + 1.0 / (6.0 * big**3)  # Σ_{k>K} 1/k²
    return q_deg**2 * (s * s + total / (2.0 * math.pi**2))


def _spread_slopes(sigma_deg: float, q_deg: float) -> tuple[float, float]:
    """First and second derivatives of :func:`rounded_spread` by σ (deg, deg⁰)."""
    s = max(sigma_deg / q_deg, 1e-9)
    k = _harmonics(s)
    damp = np.exp(-4.0 * math.pi**2 * s * s * k * k)
    first = 2.0 * s + 4.0 * s * float(np.sum(damp))
    second = (
        2.0 + 4.0 * float(np.sum(damp)) - 32.0 * math.pi**2 * s * s * float(np.sum(k * k * damp))
    )
    return q_deg * first, second


def _group_variance_var(sigma_deg: float, q_deg: float, n: int) -> float:
    """Variance (deg⁴) of one group's sample variance: ``n`` rounded repeats of a pose.

    Over where the pose falls within a count (uniform): the mean of the
    variance of the sample variance at that place plus the variance of its
    expectation (``μ₄/n − v²(n−3)/(n(n−1))`` for ``n`` draws of the rounded reading).
    """
    if sigma_deg <= 0.0 or n < 2:
        return 0.0
    s = sigma_deg / q_deg
    t = (np.arange(COUNT_GRID) + 0.5) / COUNT_GRID  # the pose within a count
    m = np.arange(-math.ceil(8.0 * s) - 1, math.ceil(8.0 * s) + 3, dtype=np.float64)
    p = ndtr((m[None, :] + 0.5 - t[:, None]) / s) - ndtr((m[None, :] - 0.5 - t[:, None]) / s)
    mean = p @ m
    c = m[None, :] - mean[:, None]
    v = np.sum(p * c**2, axis=1)
    mu4 = np.sum(p * c**4, axis=1)
    within = mu4 / n - v * v * (n - 3) / (n * (n - 1))
    return q_deg**4 * float(np.mean(within) + np.var(v))


def _sample_variance_var(sigma_deg: float, q_deg: float, n: int) -> float:
    """Variance (deg⁴) of the sample variance of ``n`` rounded repeats of one pose."""
    if sigma_deg / q_deg >= 1.0:  # rounding is Sheppard's q²/12 only: Gaussian moments
        return 2.0 * (sigma_deg**2 + q_deg**2 / 12.0) ** 2 / (n - 1)
    return _group_variance_var(sigma_deg, q_deg, n)


@dataclass(frozen=True)
class JointRepeatability:
    """One σ² (before rounding) from rounded repeats, and that estimate's spread."""

    variance_deg2: float
    #: Standard deviation of ``variance_deg2`` itself (deg²), under the model at the estimate.
    variance_sd_deg2: float


def joint_repeatability(
    sums_of_squares_deg2: ArrayLike, sizes: Sequence[int], q_deg: ArrayLike
) -> JointRepeatability:
    """σ² (deg², before rounding) shared by joints, from groups' sums of squares about their means.

    ``sums_of_squares_deg2`` is (groups, J), ``q_deg`` (J,) the joints' counts
    (J = 1: one joint's own figure). The joints' pooled sample variances add up
    to an estimate of the sum of their :func:`rounded_spread` (σ), so σ is its
    inverse there; σ² is corrected to second order for the curvature of that
    inverse (while σ ≪ q the spread grows like σ, so the square of an unbiased
    σ is biased up by σ's variance). The variance of the pooled spread follows
    from the model at the estimate (:func:`_sample_variance_var`).
    """
    ss = np.atleast_2d(np.asarray(sums_of_squares_deg2, dtype=np.float64))
    qs = np.atleast_1d(np.asarray(q_deg, dtype=np.float64))
    dof = sum(int(n) - 1 for n in sizes)
    spread = float(np.sum(ss)) / dof
    if spread <= 0.0:
        return JointRepeatability(0.0, 0.0)

    def excess(sigma: float) -> float:
        return sum(rounded_spread(sigma, float(q)) for q in qs) - spread

    sigma = float(brentq(excess, 0.0, math.sqrt(spread)))
    var_spread = (
        sum((n - 1) ** 2 * _sample_variance_var(sigma, float(q), n) for q in qs for n in sizes)
        / dof**2
    )
    slopes = [_spread_slopes(sigma, float(q)) for q in qs]
    first, second = sum(f for f, _ in slopes), sum(c for _, c in slopes)
    curvature = 2.0 * (first - sigma * second) / first**3  # d²σ²/d(spread)²
    variance = max(sigma * sigma - 0.5 * curvature * var_spread, 0.0)
    sd = 2.0 * sigma / first * math.sqrt(var_spread)  # dσ²/d(spread) · sd(spread)
    return JointRepeatability(variance, sd)


@dataclass(frozen=True)
class Repeatability:
    """Per-joint repeatability measured by repeats, and what the estimate rests on."""

    sd_deg: tuple[float, ...]
    #: Degrees of freedom of the pooled variance (readings kept − groups).
    dof: int
    #: Repeats left out as gross errors: (group, index within the group).
    rejected: tuple[tuple[int, int], ...] = ()
    #: The Gaussian degrees of freedom the estimate is worth (≤ ``dof``: a coarse arm's
    #: repeats that rarely change a count tell less than their number), for χ² bands.
    noise_dof: int = 0


def repeatability_from_repeats(
    groups: Sequence[ArrayLike], counts_per_rev: Sequence[int]
) -> Repeatability | None:
    """Per-joint repeatability (deg) from groups of repeated readings, each (k, 5) of one pose.

    Robust in two steps. Each joint's scale is first taken from the pairwise
    differences within each group (1.4826 × their median / √2, which a
    minority of bad repeats cannot move; floored at the joint's resolution, so
    that repeats that rarely change a count still allow one count); a repeat
    further than :data:`REPEAT_OUTLIER_SIGMA` of those from its group's median
    on any joint is left out (in groups of at least :data:`REPEAT_OUTLIER_MIN`;
    see :func:`_gross_repeats`). The rest give each joint's pooled sums of
    squares about the group means, from which :func:`joint_repeatability`
    takes the scatter before rounding: a fine-count arm's repeats give their
    classical variance less Sheppard's q²/12, a coarse one's (most repeats in
    one count, a few flipping to the next) give the σ whose flips they show.
    Joints whose own σ comes out below half a count share one σ fitted to all
    their flips (a few flips a joint cannot tell joints apart). The reading's
    whole variance is then q²/12 + σ², counting the rounding once. ``None``
    when no group keeps two readings.
    """
    arrays = [np.atleast_2d(np.asarray(g, dtype=np.float64)) for g in groups]
    arrays = [a for a in arrays if a.shape[0] >= 2 and a.shape[1] == N_JOINTS]
    if not arrays:
        return None
    q = count_deg(counts_per_rev)
    res = q / math.sqrt(12.0)
    unwrapped = [_wrapped(a - a[0]) for a in arrays]  # about the first: no jump at 0/360
    devs = [np.abs(u - np.median(u, axis=0)) for u in unwrapped]
    bad = _gross_repeats(unwrapped, devs, res)
    rejected = [(g, int(k)) for g, b in enumerate(bad) for k in np.flatnonzero(b)]
    kept = [u[~b] for u, b in zip(unwrapped, bad, strict=True) if np.count_nonzero(~b) >= 2]
    dof = sum(k.shape[0] - 1 for k in kept)
    if dof < 1:
        return None
    sizes = [k.shape[0] for k in kept]
    sums = np.array([np.sum((k - k.mean(axis=0)) ** 2, axis=0) for k in kept])  # (groups, 5)
    own = [joint_repeatability(sums[:, [j]], sizes, q[[j]]) for j in range(N_JOINTS)]
    variance = np.array([j.variance_deg2 for j in own])
    sd2 = np.array([j.variance_sd_deg2 for j in own]) ** 2
    # joints whose repeats stay mostly within a count show σ only by a few flips, too
    # few to tell the joints apart: they share one σ, fitted to all their flips
    shared = np.flatnonzero(variance < (q / 2.0) ** 2)
    if shared.size > 1:
        common = joint_repeatability(sums[:, shared], sizes, q[shared])
        variance[shared] = common.variance_deg2
        sd2[shared] = 0.0
        sd2[shared[0]] = (shared.size * common.variance_sd_deg2) ** 2  # of their sum
    # how many Gaussian degrees of freedom the sum of the joints' variances is worth;
    # never more than the readings give (the joints' estimates share their poses)
    worth = 2.0 * float(np.sum(variance)) ** 2 / max(float(np.sum(sd2)), 1e-300)
    noise_dof = max(1, min(dof, math.floor(worth)))
    return Repeatability(
        tuple(float(v) for v in np.sqrt(variance)), dof, tuple(rejected), noise_dof
    )


def _gross_repeats(
    unwrapped: Sequence[NDArray[np.float64]],
    devs: Sequence[NDArray[np.float64]],
    res: NDArray[np.float64],
) -> list[NDArray[np.bool_]]:
    """Which repeats of each group are gross errors (any joint beyond the threshold).

    The scale is robust (pairwise differences); with few repeats it can come
    out far too small by chance, so a suspect is confirmed only if it is also
    beyond the threshold of the classical spread of the unsuspected repeats.
    """
    diffs = []
    for u in unwrapped:
        i, j = np.triu_indices(u.shape[0], k=1)
        diffs.append(np.abs(u[i] - u[j]) / math.sqrt(2.0))
    scale = np.maximum(MAD_TO_SD * np.median(np.vstack(diffs), axis=0), res)
    suspect = [d > REPEAT_OUTLIER_SIGMA * scale for d in devs]
    clean = [
        np.where(s, np.nan, u - np.median(u, axis=0))
        for u, s in zip(unwrapped, suspect, strict=True)
    ]
    spread = np.sqrt(np.nanmean(np.vstack(clean) ** 2, axis=0))
    limit = REPEAT_OUTLIER_SIGMA * np.maximum(scale, np.nan_to_num(spread))
    return [np.any(d > limit, axis=1) & (d.shape[0] >= REPEAT_OUTLIER_MIN) for d in devs]


@dataclass(frozen=True)
class NoiseModel:
    """The error budget of one reading: per-joint resolution and repeatability, the seating.

    Angles in degrees, lengths in mm (the field names say which). The
    ``*_source`` fields say where each part came from, for the report;
    ``repeat_dof`` is the number of degrees of freedom behind the
    repeatability (0 when nothing measured it), which widens the band a χ²
    may fall in (:func:`.robust.chi2_band`).
    """

    counts_per_rev: tuple[int, ...]
    resolution_deg: tuple[float, ...]
    repeatability_deg: tuple[float, ...]
    seating_hole_mm: float
    seating_cone_mm: float
    repeat_dof: int = 0
    resolution_source: str = "the arm's counts per revolution"
    repeatability_source: str = "none measured"
    seating_source: str = DEFAULT_SEATING_SOURCE

    def __post_init__(self) -> None:
        for name in ("counts_per_rev", "resolution_deg", "repeatability_deg"):
            if len(getattr(self, name)) != N_JOINTS:
                raise ValueError(f"`{name}` must have {N_JOINTS} values, got {getattr(self, name)}")
        if any(int(c) < 1 for c in self.counts_per_rev):
            raise ValueError(f"`counts_per_rev` must be positive, got {self.counts_per_rev}")
        values = (*self.resolution_deg, *self.repeatability_deg)
        values += (self.seating_hole_mm, self.seating_cone_mm)
        if not all(math.isfinite(v) and v >= 0 for v in values):
            raise ValueError(
                "resolution_deg, repeatability_deg, seating_hole_mm and seating_cone_mm "
                "must be finite and non-negative"
            )

    @classmethod
    def from_counts(
        cls,
        counts_per_rev: Sequence[int],
        *,
        repeatability_deg: Sequence[float] = (0.0,) * N_JOINTS,
        seating_hole_mm: float = DEFAULT_SEATING_HOLE_MM,
        seating_cone_mm: float = DEFAULT_SEATING_CONE_MM,
        repeat_dof: int = 0,
    ) -> NoiseModel:
        """The model of an arm with these encoders (resolution follows from the counts)."""
        counts = tuple(int(c) for c in counts_per_rev)
        if len(counts) != N_JOINTS or any(c < 1 for c in counts):
            raise ValueError(f"`counts_per_rev` must be {N_JOINTS} positive integers, got {counts}")
        return cls(
            counts,
            resolution_deg(counts),
            tuple(float(v) for v in repeatability_deg),
            float(seating_hole_mm),
            float(seating_cone_mm),
            int(repeat_dof),
        )

    # ------------------------------------------------------------------ figures
    def joint_variance_deg2(self) -> NDArray[np.float64]:
        """Each joint's reading variance (deg²): resolution² + repeatability²."""
        return np.asarray(self.resolution_deg) ** 2 + np.asarray(self.repeatability_deg) ** 2

    def joint_sd_deg(self) -> NDArray[np.float64]:
        """The combined standard deviation of each joint's reading (deg)."""
        return np.sqrt(self.joint_variance_deg2())

    @property
    def repeatability_measured(self) -> bool:
        """Whether repeats (or a caller) measured the repeatability, rather than nothing."""
        return self.repeat_dof > 0

    def with_repeatability(
        self, sd_deg: Sequence[float], *, source: str, dof: int = 0
    ) -> NoiseModel:
        """The same model with another repeatability, and where it came from."""
        return replace(
            self,
            repeatability_deg=tuple(float(v) for v in sd_deg),
            repeat_dof=int(dof),
            repeatability_source=source,
        )

    def estimated_share(self) -> float:
        """The share of the joints' variance that the repeatability makes up (0…1)."""
        total = float(np.sum(self.joint_variance_deg2()))
        return float(np.sum(np.square(self.repeatability_deg))) / total if total > 0 else 0.0

    # -------------------------------------------------------------- covariances
    def hole_covariance(self, reading_jacobian: NDArray[np.float64]) -> NDArray[np.float64]:
        """Covariances (M, 5, 5) of hole pairs' five terms from their reading Jacobians (M, 5, 10).

        ``G diag(σ²) Gᵀ`` with each joint's variance for both holes' readings,
        plus the two balls' seating (independent, isotropic, of the tip only):
        the distance term moves by ``u · (δ⁰ − δ¹)``, variance ``2 s²``; the axes do not.
        """
        g = reading_jacobian * np.tile(self.joint_sd_deg(), 2)
        cov = g @ np.transpose(g, (0, 2, 1))
        cov[:, 0, 0] += 2.0 * self.seating_hole_mm**2
        return cov

    def tip_covariance(
        self, reading_jacobian: NDArray[np.float64], *, seating_mm: float | None = None
    ) -> NDArray[np.float64]:
        """Covariances (N, 3, 3) of tips from their reading Jacobians (N, 3, 5).

        ``P diag(σ²) Pᵀ`` plus the seating (the cone's unless ``seating_mm``),
        isotropic. A caller averaging n readings of one pose divides the joint
        part by n itself; one seating does not average away.
        """
        g = reading_jacobian * self.joint_sd_deg()
        cov = g @ np.transpose(g, (0, 2, 1))
        s = self.seating_cone_mm if seating_mm is None else float(seating_mm)
        return cov + (s**2) * np.eye(3)

    # --------------------------------------------------------------------- JSON
    def to_json(self) -> dict[str, Any]:
        """Plain JSON, units in the field names (``joint_sd_deg`` is derived, for readers)."""
        return {
            "counts_per_rev": list(self.counts_per_rev),
            "resolution_deg": list(self.resolution_deg),
            "repeatability_deg": list(self.repeatability_deg),
            "joint_sd_deg": self.joint_sd_deg().tolist(),
            "seating_hole_mm": self.seating_hole_mm,
            "seating_cone_mm": self.seating_cone_mm,
            "repeat_dof": self.repeat_dof,
            "sources": {
                "resolution": self.resolution_source,
                "repeatability": self.repeatability_source,
                "seating": self.seating_source,
            },
        }

    @classmethod
    def from_json(cls, doc: Mapping[str, Any]) -> NoiseModel:
        """The inverse of :meth:`to_json`; ``ValueError`` naming what is missing or wrong."""
        try:
            model = cls.from_counts(
                [int(c) for c in doc["counts_per_rev"]],
                repeatability_deg=[float(v) for v in doc["repeatability_deg"]],
                seating_hole_mm=float(doc["seating_hole_mm"]),
                seating_cone_mm=float(doc["seating_cone_mm"]),
                repeat_dof=int(doc.get("repeat_dof", 0)),
            )
            sources = {str(k): str(v) for k, v in dict(doc.get("sources", {})).items()}
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"noise model: missing or malformed field ({exc})") from None
        stated = doc.get("resolution_deg")
        if stated is not None and not np.allclose(stated, model.resolution_deg, rtol=1e-9):
            raise ValueError("noise model: `resolution_deg` does not follow from `counts_per_rev`")
        return replace(
            model,
            resolution_source=sources.get("resolution", model.resolution_source),
            repeatability_source=sources.get("repeatability", model.repeatability_source),
            seating_source=sources.get("seating", model.seating_source),
        )


def noise_from_session(session: Session) -> tuple[NoiseModel, list[str]]:
    """The session's noise model, and warnings (counts assumed, repeats left out).

    Counts per revolution from the header (else a 3DX's, with a warning);
    repeatability from the repeat records, one group per hole (the repeats
    of one placement); seating at the documented defaults.
    """
    warnings: list[str] = []
    counts = session.header.counts_per_rev
    if counts is None:
        counts = list(THREEDX_COUNTS_PER_REV)
        source = "assumed: a 3DX's (the session does not record the arm's)"
        warnings.append(
            f"{session.path}: the header does not record the arm's counts per revolution; "
            f"assuming a 3DX's {'/'.join(map(str, THREEDX_COUNTS_PER_REV))}"
        )
    else:
        source = "the arm's counts per revolution (session header)"
    base = replace(NoiseModel.from_counts(counts), resolution_source=source)
    groups = [
        np.array([r.joint_deg for r in session.repeats if r.hole == hole]).reshape(-1, N_JOINTS)
        for hole in (0, 1)
    ]
    rep = repeatability_from_repeats(groups, base.counts_per_rev)
    if rep is None:
        return base.with_repeatability(base.repeatability_deg, source="none: no repeats"), warnings
    n = sum(g.shape[0] for g in groups)
    if rep.rejected:
        warnings.append(
            f"{session.path}: {len(rep.rejected)} of {n} repeat records lie far from the others "
            "(a ball not seated?); left out of the repeatability"
        )
    text = f"{n} repeat records, robust ({rep.dof} degrees of freedom, worth {rep.noise_dof})"
    return base.with_repeatability(rep.sd_deg, source=text, dof=rep.noise_dof), warnings


# --------------------------------------------------------------------------- budget
@dataclass(frozen=True)
class TermBudget:
    """One residual term's standard deviation split by cause (RMS over the records).

    ``resolution`` and ``repeatability`` hold each joint's share, ``seating``
    the balls'; ``total`` is the whole (the parts add in quadrature).
    """

    term: str
    unit: str
    resolution: tuple[float, ...]
    repeatability: tuple[float, ...]
    seating: float
    total: float

    def dominant(self) -> str:
        """The largest single contribution, in words (e.g. ``resolution of joint 4``)."""
        parts = {f"resolution of joint {j + 1}": v for j, v in enumerate(self.resolution)}
        parts |= {f"repeatability of joint {j + 1}": v for j, v in enumerate(self.repeatability)}
        parts["seating"] = self.seating
        return max(parts, key=lambda k: parts[k])

    def to_json(self) -> dict[str, Any]:
        u = self.unit
        return {
            f"resolution_{u}": list(self.resolution),
            f"repeatability_{u}": list(self.repeatability),
            f"seating_{u}": self.seating,
            f"total_{u}": self.total,
            "dominant": self.dominant(),
        }


def _shares(sens2: NDArray[np.float64], var: NDArray[np.float64]) -> tuple[float, ...]:
    """RMS over records of each joint's part: sens2 (n, 5) squared sensitivities."""
    if sens2.shape[0] == 0:
        return (0.0,) * N_JOINTS
    return tuple(float(v) for v in np.sqrt(np.mean(sens2 * var, axis=0)))


def budget(
    noise: NoiseModel,
    hole_jacobian: NDArray[np.float64] | None,
    tip_jacobian: NDArray[np.float64] | None,
) -> list[TermBudget]:
    """The budget of the hole distance, the hole axes and the articulation tip.

    ``hole_jacobian`` (M, 5, 10) are the hole pairs' reading Jacobians
    (:meth:`.cost.FixtureCost.reading_jacobian`), ``tip_jacobian`` (N, 3, 5)
    the articulations' (:meth:`.articulation.ArticulationCost.reading_jacobian`).
    The axis term is one in-plane component of z⁰ × z¹, in degrees.
    """
    res2 = np.square(noise.resolution_deg)
    rep2 = np.square(noise.repeatability_deg)
    out: list[TermBudget] = []

    def term(name: str, unit: str, sens2: NDArray[np.float64], seat: float) -> TermBudget:
        res, rep = _shares(sens2, res2), _shares(sens2, rep2)
        total = math.sqrt(sum(v * v for v in (*res, *rep)) + seat**2)
        return TermBudget(name, unit, res, rep, seat, total)

    if hole_jacobian is not None and hole_jacobian.shape[0]:
        g2 = np.square(hole_jacobian)
        both = g2[:, :, :N_JOINTS] + g2[:, :, N_JOINTS:]  # the two holes' readings of a joint
        seat = math.sqrt(2.0) * noise.seating_hole_mm
        out.append(term("hole distance", "mm", both[:, 0, :], seat))
        axis = np.sum(both[:, 2:, :], axis=1) / 2.0 * np.rad2deg(1.0) ** 2
        out.append(term("hole axis", "deg", axis, 0.0))
    if tip_jacobian is not None and tip_jacobian.shape[0]:
        tip = np.sum(np.square(tip_jacobian), axis=1) / 3.0  # per axis
        out.append(term("articulation tip", "mm", tip, noise.seating_cone_mm))
    return out
