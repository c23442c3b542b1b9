"""Readings checked the moment they are taken: a wrong hole, a ball not seated or lifted.

Two kinds of check, each with its reason and a re-take:

* **Gross**, against the model the flow starts from (the nominal while
  calibrating, the calibration while verifying): a stylus in the wrong hole
  puts a pair's holes mm (or tens of mm) from the fixture's distance D, a ball
  rolled out of the cone seat puts an articulation's tip mm from the others,
  an articulation in another posture than the prompt's (the pedal pressed
  twice) points the stylus tens of degrees away or turns the wrist over.
* **Fine**, against the :class:`~idcmm.daemon.bench.running.RunningFit` of
  the readings accepted so far: each hole pair against the distance the fit
  predicts, each articulation against its place's running mean (once
  :data:`MIN_SEAT_OTHERS` are in), each repeat against the ones before it
  (their median). A ball not fully seated in a hole (0.3 mm) is refused when
  its pair lies more than :data:`PAIR_SIGMAS` standard deviations and
  :data:`FLOOR_MM` from the prediction (its noise never less than the pair's
  distance noise by the session's physical noise model, as in the review), a
  repeat beyond :data:`PREDICT_SIGMAS`;
  a ball lifted out of the cone seat when its tip sits :data:`UP_SIGMAS`
  *higher* (base z) than the place's mean (a one-sided test: a ball out of its
  seat is never lower), or :data:`SIDEWAYS_MM` and :data:`PREDICT_SIGMAS` to
  the side.

Early readings are judged by a fit that knows little, so after every accepted
reading :meth:`PromptChecks.review` looks back: a pair, an articulation or a
repeat that now stands out from the others by :data:`REVIEW_SIGMAS` is
refused after the fact and asked for again (the worst one at a time).

A re-take that reproduces a refused reading of its step (within
:data:`AGREE_MM`) is accepted: the same reading twice is what the arm
measures there, not a slip; so a check can never loop. Every refusal is a
``refusal`` record in the session (a resume keeps it; the report counts them
by :class:`RefusalKind`).
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from idcmm.calibration.collect import Insertion
from idcmm.calibration.model import KinematicModel
from idcmm.calibration.session import RefusalRecord, Session
from idcmm.calibration.solver.noise import (
    THREEDX_COUNTS_PER_REV,
    NoiseModel,
    count_deg,
    noise_from_session,
    robust_scale,
)
from idcmm.daemon.bench.running import Prediction, RunningFit, pair_noise_mm
from idcmm.daemon.bench.steps import SpatStep, Step, StepKind

#: An articulation whose tip lies this far (mm, starting model) from its place's first is refused.
MAX_SPAT_SPREAD_MM = 25.0
#: Largest difference of the stylus direction between the two holes of a pair (degrees).
MAX_PAIR_ANGLE_DEG = 5.0
#: Holes closer than this (mm) are one hole taken twice.
SAME_HOLE_MM = 5.0
#: An articulation whose stylus points this far (degrees) from the prompt's is another posture.
MAX_POSE_DEG = 15.0
#: A reading is refused at the prompt beyond this many standard deviations of the prediction …
PREDICT_SIGMAS = 3.0
#: A pair's distance, whose noise is smaller against a slip (a false refusal costs one re-take).
PAIR_SIGMAS = 2.5
#: A ball higher than its place's mean, one-sided (a ball out of its seat is never lower).
UP_SIGMAS = 2.5
#: … or after the fact, beyond this many of the fit that holds it.
REVIEW_SIGMAS = 4.0
#: … and never for less than this (mm): the arm's own scatter reaches a tenth of a mm.
FLOOR_MM = 0.15
#: A ball beside its seat's centre by this much (mm) is out of it, whatever its height.
SIDEWAYS_MM = 0.5
#: A re-take this close (mm) to a refused reading of its step repeats it: accepted.
AGREE_MM = 0.1
#: Articulations of a place before the next is judged at the prompt (fewer: a review judges it).
MIN_SEAT_OTHERS = 3
#: Repeats of one hole before their own scatter replaces the running fit's tip noise.
MIN_REPEATS_FOR_SCALE = 4


class RefusalKind(enum.StrEnum):
    """Why a reading was refused: the first word of its reason, and the report's counts."""

    WRONG_HOLE = "wrong hole"
    TILTED = "tilted"
    NOT_SEATED = "not seated"
    OUT_OF_SEAT = "out of the seat"
    WRONG_POSE = "wrong posture"
    REPEAT = "repeat differs"
    REVIEW = "stands out"

    @classmethod
    def of(cls, reason: str) -> RefusalKind | None:
        """The kind of a refusal's reason (the gross checks' say "implausible: …")."""
        for start, kind in _GROSS.items():
            if reason.startswith(start):
                return kind
        head = reason.partition(":")[0]
        return next((k for k in cls if k.value == head), None)


_GROSS = {
    "implausible: the holes come out": RefusalKind.WRONG_HOLE,
    "implausible: the stylus leans": RefusalKind.TILTED,
    "implausible: the tip is": RefusalKind.OUT_OF_SEAT,
}


def refusal_counts(session: Session) -> dict[str, int]:
    """The session's refusals by kind (those of no known kind as ``other``)."""
    counts: dict[str, int] = {}
    for r in session.refusals:
        kind = RefusalKind.of(r.reason)
        key = str(kind) if kind is not None else "other"
        counts[key] = counts.get(key, 0) + 1
    return counts


@dataclass(frozen=True)
class Retake:
    """Recorded steps found wrong after the fact: refuse them (reason), take them again."""

    steps: tuple[Step, ...]
    reason: str


def _refused(session: Session, step: Step) -> list[RefusalRecord]:
    kind = str(step.kind)
    out = []
    for r in session.refusals:
        at = r.articulation if r.refused == "spat" else r.hole
        if (r.refused, r.location, at) == (kind, step.location, step.hole):
            out.append(r)
    return out


def recorded_reading(session: Session, step: Step) -> tuple[float, ...] | None:
    """The reading the session holds for ``step`` (``None``: not recorded)."""
    if isinstance(step, SpatStep):
        rec = session.spat.get((step.location, step.hole))
        return tuple(rec.joint_deg) if rec is not None else None
    if step.kind is StepKind.REPEAT:
        for r in session.repeats:
            if (r.location, r.hole) == (step.location, step.hole):
                return tuple(r.joint_deg)
        return None
    ins = session.insertions.get((step.location, step.hole))
    return tuple(ins.joint_deg) if ins is not None else None


class PromptChecks:
    """The checks of one flow's readings; see the module docstring.

    :meth:`start` gives the model and the parameters the running fit may
    move, once the flow knows them.
    """

    def __init__(self, *, max_distance_error_mm: float) -> None:
        self.max_error = float(max_distance_error_mm)
        self.fit: RunningFit | None = None
        #: The last accepted pair's distance off D under the starting model (mm).
        self.last_error_mm: float | None = None
        self._noise_for: tuple[tuple[object, int], NoiseModel] | None = None

    def start(self, model: KinematicModel, free: Sequence[int], session: Session) -> None:
        self.fit = RunningFit(model, free)
        self.refit(session)

    @property
    def model(self) -> KinematicModel:
        assert self.fit is not None, "start first"
        return self.fit.start

    def refit(self, session: Session) -> None:
        """Fit the running model to everything the session holds (after a record or undo)."""
        if self.fit is None:
            return
        q0, q1, _ = session.pairs()
        places = {k: q for k, (_, q) in session.spat_readings().items()}
        self.fit.refit((q0, q1), places, session.hole_distance_mm)

    # ------------------------------------------------------------- the prompt
    def check(self, step: Step, insertion: Insertion, session: Session) -> str | None:
        """``None`` to accept ``insertion`` as ``step``'s reading, else the reason not to."""
        if isinstance(step, SpatStep):
            gross = self._seat_gross(step, insertion, session) or self._pose(step, insertion)
            fine = None if gross else self._seat_fine(step, insertion, session)
        else:
            gross = self._pair_gross(step, insertion, session)
            fine = None if gross else self._hole_fine(step, insertion, session)
        if gross is not None:
            return gross
        if fine is not None and self._repeats_refused(step, insertion.joint_deg, session):
            return None
        return fine

    def _repeats_refused(self, step: Step, reading: Sequence[float], session: Session) -> bool:
        """Whether ``reading`` reproduces a refused reading of ``step`` (see the docstring)."""
        refused = _refused(session, step)
        if not refused or self.fit is None:
            return False
        tips = self.fit.tips(np.array([reading, *(r.joint_deg for r in refused)]))
        return bool(np.min(np.linalg.norm(tips[1:] - tips[0], axis=1)) < AGREE_MM)

    def _seat_gross(self, step: SpatStep, insertion: Insertion, session: Session) -> str | None:
        first = next((r for (p, _), r in sorted(session.spat.items()) if p == step.location), None)
        if first is None:
            return None
        tips, _ = self.model.tip_and_axis(np.array([first.joint_deg, insertion.joint_deg]))
        gap = float(np.linalg.norm(tips[0] - tips[1]))
        if gap > MAX_SPAT_SPREAD_MM:
            return (
                f"implausible: the tip is {gap:.1f} mm from where articulation "
                f"{first.articulation + 1} put it — is it in the same seat? Seat it again"
            )
        return None

    def _pose(self, step: SpatStep, insertion: Insertion) -> str | None:
        """An articulation taken in another posture than the prompt's (a pedal pressed twice
        keeps the last one): the stylus :data:`MAX_POSE_DEG` off, or the wrist the other way."""
        assert step.spat is not None
        art = step.spat.articulations[step.hole]
        _, axes = self.model.tip_and_axis(np.array([insertion.joint_deg]))
        angle = float(np.degrees(np.arccos(np.clip(axes[0] @ np.array(art.axis), -1.0, 1.0))))
        turn = (insertion.joint_deg[3] - art.gamma_deg[3] + 180.0) % 360.0 - 180.0
        if angle <= MAX_POSE_DEG and abs(turn) <= 90.0:
            return None
        wrist = "wrist turned over" if art.wrist_flipped else "wrist normal"
        found = f"the stylus is {angle:.0f}° off the posture asked for"
        if abs(turn) > 90.0:
            found = "the wrist is the other way round"
        return (
            f"{RefusalKind.WRONG_POSE}: {found} (pedal pressed twice?) — tilt the stylus "
            f"{art.tilt_deg:.0f}° toward {art.toward_deg:.0f}°, {wrist}, and press once"
        )

    def _seat_fine(self, step: SpatStep, insertion: Insertion, session: Session) -> str | None:
        others = _place_readings(session, step.location)
        if self.fit is None or len(others) < MIN_SEAT_OTHERS:
            return None
        pred = self.fit.tip_off(insertion.joint_deg, others)
        if not _out_of_seat(pred, PREDICT_SIGMAS, UP_SIGMAS):
            return None
        up = float(pred.deviation[2])
        return (
            f"{RefusalKind.OUT_OF_SEAT}: the tip is {pred.size_mm():.2f} mm from the place's other "
            f"articulations ({abs(up):.2f} mm {'higher' if up > 0 else 'lower'}; "
            f"{pred.sigmas():.1f} σ) — is the ball down in the seat? Seat it again"
        )

    def _pair_gross(self, step: Step, insertion: Insertion, session: Session) -> str | None:
        partner = step.partner(session)
        if partner is None:
            if step.kind is not StepKind.REPEAT:
                self.last_error_mm = None
            return None
        (p0, p1), (z0, z1) = self.model.tip_and_axis(np.array([partner, insertion.joint_deg]))
        dist = float(np.linalg.norm(p0 - p1))
        angle = float(np.degrees(np.arccos(np.clip(z0 @ z1, -1.0, 1.0))))
        err = dist - session.hole_distance_mm
        other = 1 - step.hole
        if abs(err) > self.max_error:
            asked = f"is the stylus in hole {step.hole}?"
            if dist < SAME_HOLE_MM:
                asked = (
                    f"the same hole twice, or the pedal pressed twice? Put it in hole {step.hole}"
                )
            return (
                f"implausible: the holes come out {dist:.2f} mm apart, the fixture's are "
                f"{session.hole_distance_mm:.2f} mm — {asked}. Insert again (if hole {other} "
                "was the wrong one, undo it)"
            )
        if angle > MAX_PAIR_ANGLE_DEG:
            return (
                f"implausible: the stylus leans {angle:.1f}° differently than in hole "
                f"{other} — hold it along the hole's axis and insert again"
            )
        self.last_error_mm = err
        return None

    def _hole_fine(self, step: Step, insertion: Insertion, session: Session) -> str | None:
        if self.fit is None:
            return None
        if step.kind is StepKind.REPEAT:
            return self._repeat_fine(step, insertion.joint_deg, session)
        partner = step.partner(session)
        if partner is None:
            return None
        q0, q1 = (
            (partner, insertion.joint_deg) if step.hole == 1 else (insertion.joint_deg, partner)
        )
        noise = pair_noise_mm(self.fit, np.array([q0]), np.array([q1]), self._noise(session))
        pred = self.fit.pair(q0, q1, session.hole_distance_mm, float(noise[0]))
        if pred.sigmas() <= PAIR_SIGMAS or pred.size_mm() <= FLOOR_MM:
            return None
        return (
            f"{RefusalKind.NOT_SEATED}: the holes come out {float(pred.deviation[0]):+.2f} mm off "
            f"the distance the readings so far predict ({pred.sigmas():.1f} σ) — is the ball fully "
            f"seated in hole {step.hole}? Insert again"
        )

    def _repeat_fine(self, step: Step, reading: Sequence[float], session: Session) -> str | None:
        assert self.fit is not None
        before = [r.joint_deg for r in session.repeats if r.hole == step.hole]
        if not before:
            return None
        found = self._repeat_deviations(np.array([reading, *before]), session, len(before))
        size, beyond, sig = (float(v[0]) for v in found)
        if sig <= PREDICT_SIGMAS or beyond <= FLOOR_MM:
            return None
        return (
            f"{RefusalKind.REPEAT}: hole {step.hole} is {size:.2f} mm from where the repeats "
            f"before put it ({beyond:.2f} mm beyond the encoders' counts, {sig:.1f} σ) — is it "
            "the same hole, fully seated? Insert again"
        )

    def _repeat_deviations(
        self, q: NDArray[np.float64], session: Session, others: int | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Each of the repeats ``q`` of one hole against the median of ``others`` of them (the
        last ones; default all): its tip's distance (mm), the distance beyond one encoder
        count of each joint (the part the arm's resolution cannot explain, mm), and that in
        standard deviations of the repeats' scatter."""
        assert self.fit is not None
        ref = q[len(q) - (others or len(q)) :]
        med = np.median(ref, axis=0)
        dq = q - med
        excess = np.sign(dq) * np.maximum(np.abs(dq) - count_deg(_counts(session)), 0.0)
        tips = self.fit.tips(np.vstack([med, q, med + excess]))
        n = len(q)
        size = np.linalg.norm(tips[1 : n + 1] - tips[0], axis=1)
        beyond = tips[n + 1 :] - tips[0]
        sd = self._repeat_sd(self.fit.tips(ref)) * np.sqrt(1.0 + 1.0 / len(ref))
        return size, np.linalg.norm(beyond, axis=1), np.max(np.abs(beyond), axis=1) / sd

    def _repeat_sd(self, tips: NDArray[np.float64]) -> float:
        assert self.fit is not None
        if len(tips) >= MIN_REPEATS_FOR_SCALE:
            return max(self.fit.tip_mm / 2, robust_scale(tips - np.median(tips, axis=0)))
        return self.fit.tip_mm

    # ---------------------------------------------------------- after the fact
    def review(self, steps: Sequence[Step], session: Session) -> Retake | None:
        """The recorded reading that stands out most, if one does (see the module docstring)."""
        if self.fit is None:
            return None
        found = [*self._review_pairs(steps, session), *self._review_seats(steps, session)]
        found += self._review_repeats(steps, session)
        found = [f for f in found if not self._confirmed(f[1], session)]
        if not found:
            return None
        _, retake = max(found, key=lambda f: f[0])
        return retake

    def _noise(self, session: Session) -> NoiseModel:
        """The session's physical noise model (its repeats so far), kept while they stay."""
        key = (session.path, len(session.repeats))
        if self._noise_for is None or self._noise_for[0] != key:
            self._noise_for = (key, noise_from_session(session)[0])
        return self._noise_for[1]

    def _confirmed(self, retake: Retake, session: Session) -> bool:
        """A recorded reading that repeats a refused one of its step is kept."""
        for step in retake.steps:
            reading = recorded_reading(session, step)
            if reading is not None and self._repeats_refused(step, reading, session):
                return True
        return False

    def _review_pairs(self, steps: Sequence[Step], session: Session) -> list[tuple[float, Retake]]:
        assert self.fit is not None
        q0, q1, locs = session.pairs()
        if len(locs) < 3:
            return []
        noise = pair_noise_mm(self.fit, q0, q1, self._noise(session))
        worst = self.fit.stand_out_pairs((q0, q1), session.hole_distance_mm, noise)
        if worst is None:
            return []
        k, sig, size = worst
        if sig <= REVIEW_SIGMAS or size <= FLOOR_MM:
            return []
        loc = int(locs[k])
        pair = tuple(s for s in steps if s.kind is StepKind.INSERTION and s.location == loc)
        reason = (
            f"{RefusalKind.REVIEW}: location {loc}'s holes are {size:.2f} mm off the distance "
            f"every other pair predicts ({sig:.1f} σ) — place the cuboid there again, both holes"
        )
        return [(sig, Retake(pair, reason))] if pair else []

    def _review_seats(self, steps: Sequence[Step], session: Session) -> list[tuple[float, Retake]]:
        assert self.fit is not None
        found: list[tuple[float, Retake]] = []
        for place, (arts, q) in session.spat_readings().items():
            if len(arts) < 3:
                continue
            for art, pred in zip(arts, self.fit.place_deviations(q), strict=True):
                if not _out_of_seat(pred, REVIEW_SIGMAS):
                    continue
                step = next(
                    (s for s in steps if isinstance(s, SpatStep)
                     and (s.location, s.hole) == (place, art)), None
                )  # fmt: skip
                if step is not None:
                    reason = (
                        f"{RefusalKind.REVIEW}: articulation {art + 1} at place {place + 1} is "
                        f"{pred.size_mm():.2f} mm from the others ({pred.sigmas():.1f} σ) — "
                        "seat the ball there again"
                    )
                    found.append((pred.sigmas(), Retake((step,), reason)))
        return found

    def _review_repeats(
        self, steps: Sequence[Step], session: Session
    ) -> list[tuple[float, Retake]]:
        assert self.fit is not None
        found: list[tuple[float, Retake]] = []
        for hole in (0, 1):
            recs = [r for r in session.repeats if r.hole == hole]
            if len(recs) < 3:
                continue
            size, beyond, sig = self._repeat_deviations(
                np.array([r.joint_deg for r in recs]), session
            )
            i = int(np.argmax(np.where(beyond > FLOOR_MM, sig, 0.0)))
            if sig[i] <= REVIEW_SIGMAS or beyond[i] <= FLOOR_MM:
                continue
            r = recs[i]
            step = next(
                (s for s in steps if s.kind is StepKind.REPEAT
                 and (s.location, s.hole) == (r.location, hole)), None
            )  # fmt: skip
            if step is not None:
                reason = (
                    f"{RefusalKind.REVIEW}: repeat {r.location + 1}'s hole {hole} is "
                    f"{size[i]:.2f} mm from the other repeats ({sig[i]:.1f} σ) — insert there again"
                )
                found.append((float(sig[i]), Retake((step,), reason)))
        return found


def _counts(session: Session) -> tuple[int, ...]:
    """The arm's counts per revolution from the session's header (else a 3DX's)."""
    counts = session.header.counts_per_rev
    return tuple(counts) if counts else THREEDX_COUNTS_PER_REV


def _out_of_seat(pred: Prediction, sigmas: float, up_sigmas: float | None = None) -> bool:
    """A ball lifted from the cone seat sits higher (base z) than the place's other
    articulations put it (beyond ``up_sigmas``, one-sided; default ``sigmas``); one that
    rolled out is also far to the side."""
    up = float(pred.deviation[2])
    if up > FLOOR_MM and up / float(pred.sd[2]) > (sigmas if up_sigmas is None else up_sigmas):
        return True
    return pred.size_mm() > SIDEWAYS_MM and pred.sigmas() > sigmas


def _place_readings(session: Session, place: int) -> NDArray[np.float64]:
    rows = [r.joint_deg for (p, _), r in sorted(session.spat.items()) if p == place]
    return np.array(rows, dtype=np.float64).reshape(-1, 5)
