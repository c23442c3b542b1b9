"""Solve a recorded session: refuse what cannot be solved, leave out its mistakes, judge the rest.

:func:`calibrate_session` turns a session into a :class:`Calibration`:

1. refuses a session it cannot solve (an incomplete location, D outside the
   fixture's bounds) and a design that cannot identify its free parameters
   (:class:`DesignRefused`: too few degrees of freedom, or a parameter the
   data cannot see beyond the invariances every fixture has);
2. builds the physical noise model from the session (:mod:`.noise`);
3. screens the training records for gross errors (:func:`.robust.screen`)
   and names each one with the command that re-measures it;
4. fits the records that remain with the requested strategy (:mod:`.fit`);
5. judges the result (:class:`Verdict`): consistent with the noise model,
   and better than the nominal on the held-out records (:mod:`.heldout`).

Only an accepted calibration should be written; the command line enforces it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from idcmm.calibration.fileio import jsonable
from idcmm.calibration.model import INDEX_D, N_PARAMETERS, KinematicModel
from idcmm.calibration.session import Session
from idcmm.calibration.solver.fit import (
    HELD_REASONS,
    FitData,
    FitOptions,
    FitResult,
    Method,
    choose_free,
    fit,
)
from idcmm.calibration.solver.heldout import articulation_spread, brief, held_out, usable_places
from idcmm.calibration.solver.identify import PREFER_TO_FIX, REASONS
from idcmm.calibration.solver.noise import TermBudget, budget, noise_from_session
from idcmm.calibration.solver.records import Training, name_outliers
from idcmm.calibration.solver.robust import Consistency, Screen, consistency, screen, subset
from idcmm.calibration.uncertainty import CalibrationCovariance

#: What no fixture design can see, whatever it measures (held by the analysis, not refused).
ALWAYS_UNSEEN: frozenset[str] = frozenset(PREFER_TO_FIX)
#: Degrees of freedom a design must leave after every unknown is estimated.
MIN_DOF = 1


class DesignRefused(ValueError):
    """The session's design cannot identify its free parameters: refused before solving."""


@dataclass(frozen=True)
class Verdict:
    """Whether a calibration may be written, and every reason it may not."""

    consistency: Consistency
    reasons: tuple[str, ...]
    #: Better than the nominal on held-out hole pairs / cone-seat places (None: none held out).
    better_holes: bool | None
    better_articulation: bool | None

    @property
    def accepted(self) -> bool:
        return not self.reasons

    def to_json(self) -> dict[str, Any]:
        return {
            "accepted": self.accepted,
            "reasons": list(self.reasons),
            "consistency": self.consistency.to_json(),
            "better_than_nominal_holes": self.better_holes,
            "better_than_nominal_articulation": self.better_articulation,
        }


@dataclass
class Calibration:
    """A solved session: the fit, its mistakes, its budget, the held-out figures, the model."""

    result: FitResult
    model: KinematicModel
    training_locations: list[int]
    validation_locations: list[tuple[str, int]]
    validation_before: dict[str, Any] | None
    validation_after: dict[str, Any] | None
    #: The records left out as gross errors, JSON-ready (``kind``, ``location``/``hole`` or
    #: ``place``/``articulation``, ``score`` in σ, ``excluded``, ``message``, ``command``).
    outliers: list[dict[str, Any]]
    session_digest: str
    warnings: list[str]
    #: Articulation spread (the single-point articulation test's figures) on the
    #: held-out cone-seat places, nominal and calibrated, and on the training places.
    articulation_before: dict[str, Any] | None = None
    articulation_after: dict[str, Any] | None = None
    articulation_training: dict[str, Any] | None = None
    screen: Screen | None = None
    verdict: Verdict | None = None
    budget: list[TermBudget] = field(default_factory=list)

    def refusal(self) -> str | None:
        """Why this calibration must not be written (``None``: it may be)."""
        if not self.result.success:
            return f"the solve did not converge ({self.result.message})"
        if self.verdict is not None and not self.verdict.accepted:
            return "the calibration is refused: " + "; ".join(self.verdict.reasons)
        return None

    def summary(self) -> dict[str, Any]:
        """Everything a report or the file's provenance needs, JSON-ready."""
        r = self.result
        return {
            "method": r.method.value,
            "paper": r.method is Method.PAPER,
            "success": bool(r.success),
            "message": r.message,
            "session_digest": self.session_digest,
            "stages": [s.as_dict() for s in r.stages],
            "training_locations": len(self.training_locations),
            "validation_locations": len(self.validation_locations),
            **_identifiability(r),
            "noise": r.noise.to_json(),
            "budget": {f"{b.term.replace(' ', '_')}": b.to_json() for b in self.budget},
            "uncertainty": r.uncertainty,
            "predicted_distance_sd_mm": r.predicted_distance_sd_mm,
            "validation_before": brief(self.validation_before),
            "validation_after": brief(self.validation_after),
            "articulation_before": brief(self.articulation_before),
            "articulation_after": brief(self.articulation_after),
            "articulation_training": brief(self.articulation_training),
            "tip_offset_along_stylus": self.tip_offset_note(),
            "joint_noise": r.joint_noise,
            "chi2": r.chi2.to_json(),
            "robust_scale": self.screen.scale if self.screen is not None else None,
            "outliers": self.outliers,
            "verdict": self.verdict.to_json() if self.verdict is not None else None,
            "warnings": self.warnings,
        }

    def tip_offset_note(self) -> dict[str, Any]:
        """Whether hz (the tip along the stylus) was seen, in words and numbers."""
        r = self.result
        if "hz" in r.free:
            return {
                "identified": True,
                "uncertainty_mm": r.uncertainty.get("hz"),
                "message": f"hz is identified by the articulations at {r.articulation_places} "
                f"cone-seat places ({r.articulation_readings} articulations)",
            }
        return {
            "identified": False,
            "uncertainty_mm": None,
            "message": "hz held at nominal: " + HELD_REASONS["hz"]
            if "hz" in r.held_by_construction
            else "hz held at nominal",
        }


def _identifiability(r: FitResult) -> dict[str, Any]:
    ident = r.identifiability
    return {
        "free": list(r.free),
        "fixed": list(r.fixed),
        "unidentifiable": [
            {
                "direction": d.name,
                "held": p,
                "reason": REASONS.get(p, "no effect on distances or parallelism"),
            }
            for d, p in zip(ident.unidentifiable, ident.to_fix, strict=True)
        ],
        "singular_at_solution": [
            {
                "direction": d.name,
                "relative_singular_value": d.relative_singular_value,
                "reason": "numerically singular at the solution; the prior holds it",
            }
            for d in r.identifiability_at_solution.unidentifiable
        ],
        "weak": [
            {"direction": d.name, "relative_singular_value": d.relative_singular_value}
            for d in ident.weak
        ],
        "condition_number": ident.condition_number,
        "scale_relative_singular_value": r.scale_relative_singular_value,
        "held_by_construction": [
            {"parameter": p, "reason": HELD_REASONS[p]} for p in r.held_by_construction
        ],
    }


def _check_session(
    session: Session, hole_distance_mm: float | None, holdout: int
) -> tuple[float, tuple[float, float]]:
    """Refuse what cannot be solved at all; the certified D and its bounds."""
    incomplete = session.incomplete_locations()
    if incomplete:
        detail = ", ".join(
            f"location {loc} has only hole {next(h for (lc, h) in session.insertions if lc == loc)}"
            for loc in incomplete
        )
        raise ValueError(
            f"{session.path}: incomplete location(s): {detail}; "
            "re-measure the missing hole or undo it"
        )
    fixture = session.header.fixture
    d_cert = fixture.hole_distance_mm if hole_distance_mm is None else float(hole_distance_mm)
    lo, hi = fixture.bounds_mm
    if not lo <= d_cert <= hi:
        raise ValueError(
            f"{session.path}: hole distance D = {d_cert} mm lies outside the fixture bounds "
            f"[{lo}, {hi}] mm"
        )
    if int(holdout) != holdout or holdout < 0:
        raise ValueError(f"`holdout` must be a non-negative integer, got {holdout!r}")
    return d_cert, (lo, hi)


def _training(
    session: Session, holdout: int, gen: np.random.Generator, warnings: list[str]
) -> tuple[Training, list[int], dict[int, NDArray[np.float64]]]:
    """The training records, the locations drawn out, and the session's held-out places."""
    train = session.complete_locations(validation=False)
    drawn: list[int] = []
    if holdout:
        if holdout > len(train) - 2:
            raise ValueError(
                f"`holdout` {holdout} leaves fewer than 2 of the {len(train)} complete "
                "locations for training"
            )
        drawn = sorted(int(v) for v in gen.choice(train, size=int(holdout), replace=False))
        train = [loc for loc in train if loc not in drawn]
    if len(train) < 2:
        raise ValueError(
            f"{session.path}: need at least 2 complete fixture locations to train on, "
            f"found {len(train)}"
        )
    q0, q1, locs = session.pairs(train)
    places = usable_places(session, warnings)
    # cone-seat places the session's plan held out (the guided flow's): never trained on
    own_held = {int(p) for p in session.header.meta.get("held_out_places", ())}
    held = {p: q for p, (_, q) in places.items() if p in own_held}
    kept = {p: v for p, v in places.items() if p not in own_held}
    ids = tuple((p, a) for p, (arts, _) in kept.items() for a in arts)
    training = Training(locs, q0, q1, ids, {p: q for p, (_, q) in kept.items()})
    return training, drawn, held


def check_design(
    session: Session, data: FitData, x_nom: NDArray[np.float64], options: FitOptions
) -> None:
    """Refuse, before solving, a design that cannot identify its free parameters.

    Two ways: fewer equations than unknowns plus :data:`MIN_DOF` (3 per hole
    pair and per articulation; the free parameters and 3 per cone-seat place),
    or a parameter the data cannot see beyond :data:`ALWAYS_UNSEEN` (the
    condition number is infinite without holding it, and holding it would
    leave it at the nominal, unseen, while the report claims a calibration).
    """
    free, ident, _ = choose_free(
        data.holes,
        x_nom,
        fix=options.fix,
        free_hole_distance=options.free_hole_distance,
        arts=data.arts,
    )
    unseen = sorted(set(ident.to_fix) - ALWAYS_UNSEEN)
    n_art = data.arts.n_readings if data.arts is not None else 0
    n_places = data.arts.n_places if data.arts is not None else 0
    unknowns = len(free) + len(unseen) + 3 * n_places
    rows = 3 * data.holes.n_locations + 3 * n_art
    if not unseen and rows - unknowns >= MIN_DOF:
        return
    given = (
        f"{data.holes.n_locations} hole pairs and {n_art} articulations give {rows} equations "
        f"for {unknowns} unknowns"
    )
    if rows - unknowns < MIN_DOF:
        need = math.ceil((unknowns + MIN_DOF - 3 * n_art) / 3)
        raise DesignRefused(
            f"{session.path}: the design leaves {rows - unknowns} degrees of freedom ({given}); "
            f"measure at least {need} locations (necessary, not sufficient: the guided default "
            "plans enough), nothing was solved"
        )
    raise DesignRefused(  # enough equations, but they do not see every direction
        f"{session.path}: the design cannot identify {', '.join(unseen)} (condition number ∞; "
        f"{given}); measure more locations, spread over plate heights and wrist postures "
        "(the guided default plans enough), nothing was solved"
    )


def minimum_locations(places: int = 0, articulations: int = 0) -> int:
    """The fewest training locations :func:`check_design` could accept (necessary only).

    Counts as it does: every parameter but :data:`ALWAYS_UNSEEN` (and ``hz``
    once there are cone-seat records) plus 3 per place, against 3 equations per
    hole pair and per articulation; at least 2 locations. A planner can refuse
    a design below it before anything is measured.
    """
    unknowns = N_PARAMETERS - len(ALWAYS_UNSEEN) + (1 if places else 0) + 3 * places
    need = unknowns + MIN_DOF - 3 * places * articulations
    return max(2, math.ceil(need / 3))


# ----------------------------------------------------------------------- solving
def calibrate_session(
    session: Session,
    nominal: KinematicModel,
    options: FitOptions | None = None,
    *,
    seed: int | None = 0,
    holdout: int = 0,
    validate: Session | None = None,
    hole_distance_mm: float | None = None,
) -> Calibration:
    """Solve a session (see the module docstring), refusing what cannot be solved.

    Refuses (``ValueError``, naming the location or value): an incomplete
    location, fewer than 2 complete training locations, D outside the
    fixture bounds; :class:`DesignRefused` for a design that cannot identify
    its free parameters. ``holdout`` complete locations (drawn with ``seed``),
    the session's ``validation`` locations, the cone-seat places its header
    lists as ``meta.held_out_places`` and every complete location and place
    of ``validate`` are never trained on; they give the before/after figures.
    """
    opts = options or FitOptions()
    d_cert, bounds = _check_session(session, hole_distance_mm, holdout)
    gen = np.random.default_rng(seed)
    warnings = list(session.warnings)
    training, drawn, own_places = _training(session, holdout, gen, warnings)
    noise, said = noise_from_session(session)
    warnings += said
    x_nom = nominal.to_vector()
    x_nom[INDEX_D] = d_cert
    data = training.data(nominal.beta_deg)
    check_design(session, data, x_nom, opts)
    free, _, _ = choose_free(
        data.holes,
        x_nom,
        fix=opts.fix,
        free_hole_distance=opts.free_hole_distance,
        arts=data.arts,
    )
    lm_free = np.array(sorted({*free, *([INDEX_D] if opts.free_hole_distance else [])}))
    found = screen(data, x_nom, lm_free, noise, prior_weight=opts.prior_weight)
    q0, q1, spat = training.inliers(found)
    result = fit(
        q0,
        q1,
        nominal,
        spat=spat,
        options=opts,
        noise=found.noise,
        hole_distance_mm=d_cert,
        bounds_mm=bounds,
        rng=gen,
    )
    held = held_out(session, validate, drawn, own_places, warnings)
    if held.locations:  # predicted where the fit never looked, not where it fitted
        result = replace(
            result, predicted_distance_sd_mm=result.predicted_distance_sd(held.q0, held.q1)
        )
    before = held.figures(x_nom, d_cert, nominal.beta_deg)
    after = held.figures(result.x, d_cert, nominal.beta_deg)
    outliers = name_outliers(session, training, found, data, nominal.beta_deg)
    warnings += [
        f"{o['message']} ({o['score']:.0f} sigma): excluded from the fit" for o in outliers
    ]
    agreed = consistency(found, counts_recorded=session.header.counts_per_rev is not None)
    verdict = judge(agreed, before, after, warnings, held.locations, list(held.places))
    cal = Calibration(
        result=result,
        model=result.model,
        training_locations=[int(v) for v in training.locations],
        validation_locations=held.locations,
        validation_before=before[0],
        validation_after=after[0],
        outliers=outliers,
        session_digest=session.digest,
        warnings=warnings,
        articulation_before=before[1],
        articulation_after=after[1],
        articulation_training=_training_spread(result, spat, nominal.beta_deg),
        screen=found,
        verdict=verdict,
        budget=_budget(result, subset(data, found.holes_in, found.arts_in)),
    )
    cal.model = _with_provenance(cal, session, nominal, opts, seed=seed, holdout=holdout)
    return cal


def _training_spread(
    result: FitResult, spat: Mapping[int, NDArray[np.float64]], beta_deg: Sequence[float]
) -> dict[str, Any] | None:
    return articulation_spread(result.x, spat, beta_deg) if spat else None


def _budget(result: FitResult, data: FitData) -> list[TermBudget]:
    """The noise budget over the records the fit used, at its solution."""
    holes = data.holes.with_weights(np.ones(5)).reading_jacobian(result.x)
    tips = data.arts.reading_jacobian(result.x) if data.arts is not None else None
    return budget(result.noise, holes, tips)


def judge(
    agreed: Consistency,
    before: tuple[dict[str, Any] | None, dict[str, Any] | None],
    after: tuple[dict[str, Any] | None, dict[str, Any] | None],
    warnings: list[str],
    held_locations: Sequence[tuple[str, int]] = (),
    held_places: Sequence[int] = (),
) -> Verdict:
    """Accept a calibration only when consistent and better than the nominal where held out.

    A refusal says what to measure again: more training locations (the fit
    did not find the arm), or the held-out record that is worst after it (a
    mistake there makes any calibration look bad).
    """
    reasons = list(agreed.reasons)
    warnings.extend(agreed.notes)
    better_holes = better_arts = None
    if before[0] is not None and after[0] is not None:
        b, a = before[0]["mean_mm"], after[0]["mean_mm"]
        better_holes = a < b
        if not better_holes:
            reasons.append(
                f"held-out hole-distance error {a:.4f} mm is not better than the nominal's "
                f"{b:.4f} mm" + _remedy(after[0]["per_location_mm"], held_locations)
            )
    if before[1] is not None and after[1] is not None:
        b, a = before[1]["two_sigma_mm"], after[1]["two_sigma_mm"]
        better_arts = a < b
        if not better_arts:
            per_place = after[1]["per_place_max_mm"]
            worst = int(np.argmax(per_place))
            name = held_places[worst] if len(held_places) == len(per_place) else worst
            reasons.append(
                f"held-out articulation spread (2 sigma) {a:.4f} mm is not better than the "
                f"nominal's {b:.4f} mm: take more cone-seat places, or re-measure held-out "
                f"cone-seat place {name} (an articulation {per_place[worst]:.3f} mm off its "
                "point after calibrating, the worst)"
            )
    if better_holes is None and better_arts is None:
        warnings.append(
            "no held-out data: nothing shows this calibration beats the nominal "
            "(use --holdout K or --validate SESSION)"
        )
    return Verdict(agreed, tuple(reasons), better_holes, better_arts)


def _remedy(errors_mm: Sequence[float], where: Sequence[tuple[str, int]]) -> str:
    """What to measure again when the held-out holes refuse a calibration."""
    text = (
        ": measure more training locations, over both plate heights and wrist postures "
        "(the guided default plans enough)"
    )
    if len(where) == len(errors_mm) and len(where) > 0:
        k = int(np.argmax(errors_mm))
        path, loc = where[k]
        text += (
            f", or re-measure held-out location {loc} of {path} "
            f"(off by {errors_mm[k]:.3f} mm after calibrating, the worst)"
        )
    return text


# -------------------------------------------------------------------- provenance
#: The summary's entries the calibration file keeps as its provenance statistics.
PROVENANCE_STATISTICS = (
    "stages", "training_locations", "validation_locations", "validation_before",
    "validation_after", "articulation_before", "articulation_after", "articulation_training",
    "tip_offset_along_stylus", "held_by_construction", "joint_noise",
    "predicted_distance_sd_mm", "uncertainty", "noise", "budget", "outliers", "verdict",
    "unidentifiable", "condition_number",
)  # fmt: skip


def _with_provenance(
    cal: Calibration,
    session: Session,
    nominal: KinematicModel,
    opts: FitOptions,
    *,
    seed: int | None,
    holdout: int,
) -> KinematicModel:
    """The calibrated model, carrying how it was made (settings, session, statistics)."""
    r = cal.result
    summary = cal.summary()
    provenance = {
        "method": r.method.value if r.method is not Method.PAPER else "spsa (paper)",
        "settings": {
            "paper": r.method is Method.PAPER,
            "tuned_spsa": r.method is Method.TUNED,
            "iterations": opts.iterations,
            "seed": seed,
            "holdout": holdout,
            "fixed": list(r.fixed),
            "free_hole_distance": opts.free_hole_distance,
            "prior_weight": opts.prior_weight,
            "stages": [s.settings for s in r.stages],
        },
        "session": {"path": session.path, "digest": session.digest},
        "nominal_digest": nominal.digest(),
        "statistics": {k: summary[k] for k in PROVENANCE_STATISTICS},
    }
    arm = nominal.arm or (dict(session.header.arm) if session.header.arm else None)
    # what the file keeps of its own error (idcmm.calibration.uncertainty)
    why = {n: HELD_REASONS.get(n, REASONS.get(n, "held at its nominal value")) for n in r.fixed}
    covariance = CalibrationCovariance(r.free, r.covariance, why, r.noise)
    return KinematicModel.from_vector(
        r.x,
        beta_deg=nominal.beta_deg,
        arm=arm,
        provenance=jsonable(provenance),
        covariance=covariance,
    )


__all__ = [
    "Calibration",
    "DesignRefused",
    "Verdict",
    "calibrate_session",
    "check_design",
    "judge",
    "minimum_locations",
]
