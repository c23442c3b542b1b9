"""The physical noise model: what scatters a reading, joint by joint and at the seat.

A reading's error has three parts (DESIGN.md, "Measurement errors"):

* **resolution** — each joint's encoder rounds to whole counts: a uniform
  error of one count ``q = 360° / counts_per_rev``, standard deviation
  ``q / √12``. The counts come from the session header (the arm's own
  figures); a session that does not record them gets a 3DX's
  (:data:`THREEDX_COUNTS_PER_REV`) and a warning.
* **repeatability** — how far a joint's reading scatters when the operator
  takes the same pose again. Measured by the session's repeat records (one
  fixture placement measured again and again) with a robust estimator
  (:func:`repeatability_from_repeats`): a repeat far from the others (a ball
  not seated) is left out first, the rest give a classical pooled variance,
  from which the rounding's own q²/12 is taken away. Never taken from a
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


@dataclass(frozen=True)
class Repeatability:
    """Per-joint repeatability measured by repeats, and what the estimate rests on."""

    sd_deg: tuple[float, ...]
    #: Degrees of freedom of the pooled variance (readings kept − groups).
    dof: int
    #: Repeats left out as gross errors: (group, index within the group).
    rejected: tuple[tuple[int, int], ...] = ()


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
    see :func:`_gross_repeats`). The rest give the classical pooled variance
    about each group's mean, whose expectation is repeatability² + q²/12, and
    the rounding's q²/12 is taken away (floored at 0). A joint whose kept repeats
    of a group stay within one count has shown nothing beyond its resolution
    there (whether one reading flips to the next count depends on where the
    pose falls within a count, not on the joint) and adds 0. ``None`` when no
    group keeps two readings.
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
    sum_sq = np.zeros(N_JOINTS)
    dof = 0
    for u, b in zip(unwrapped, bad, strict=True):
        kept = u[~b]
        if kept.shape[0] < 2:
            continue
        spread = kept.max(axis=0) - kept.min(axis=0)
        ss = np.sum((kept - kept.mean(axis=0)) ** 2, axis=0) - (kept.shape[0] - 1) * res**2
        sum_sq += np.where(spread <= q * (1.0 + 1e-9), 0.0, np.maximum(ss, 0.0))
        dof += kept.shape[0] - 1
    if dof < 1:
        return None
    return Repeatability(tuple(float(v) for v in np.sqrt(sum_sq / dof)), dof, tuple(rejected))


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
    text = f"{n} repeat records, robust ({rep.dof} degrees of freedom)"
    return base.with_repeatability(rep.sd_deg, source=text, dof=rep.dof), warnings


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
