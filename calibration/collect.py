"""Turning a stream of readings into still, averaged insertions.

An insertion is only as good as the stillness of the arm while it is taken:
the operator seats the stylus, holds still and presses the pedal. The
:class:`Collector` keeps the last second or so of readings; on a pedal press
it takes the readings of a window just before the press, refuses them if the
arm moved ("hold still", with the joint that moved and by how much), and
otherwise returns their mean and standard deviation.

This module takes *any* iterable of reading-like objects (``t`` in seconds,
``joint_deg`` with five angles, ``buttons`` as a bitmask) — the driver's
``JointReading`` fits, and so does anything a test builds — so calibration
stays free of the driver (see DESIGN.md).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Protocol


class ReadingLike(Protocol):
    t: float
    joint_deg: Sequence[float]
    buttons: int


@dataclass(frozen=True)
class Insertion:
    """The averaged readings of one still window."""

    joint_deg: tuple[float, ...]
    joint_std_deg: tuple[float, ...]
    samples: int
    t: float  # time of the press, in the readings' clock
    pedal: int  # bit index of the pedal that was pressed


class NotStillError(ValueError):
    """The arm moved during the window: the operator must hold still."""

    def __init__(self, joint: int, spread_deg: float, limit_deg: float) -> None:
        self.joint, self.spread_deg, self.limit_deg = joint, spread_deg, limit_deg
        super().__init__(
            f"hold still: joint {joint + 1} moved {spread_deg:.3f} deg during the window "
            f"(limit {limit_deg:.3f} deg)"
        )


class TooFewSamplesError(ValueError):
    """The window holds too few readings (the stream stalled or the press came too early)."""


@dataclass(frozen=True)
class StillnessRule:
    """How still is still: the window before the press and the largest spread allowed.

    ``max_spread_deg`` bounds the peak-to-peak range of every joint over the
    window: it catches a slow drift that a standard deviation alone hides.
    """

    window_s: float = 0.25
    max_spread_deg: float = 0.05
    min_samples: int = 10


def average_window(
    readings: Sequence[ReadingLike], *, t_press: float, pedal: int, rule: StillnessRule
) -> Insertion:
    """Mean and standard deviation of the readings in ``[t_press - window_s, t_press]``."""
    window = [r for r in readings if t_press - rule.window_s <= r.t <= t_press]
    if len(window) < rule.min_samples:
        raise TooFewSamplesError(
            f"only {len(window)} readings in the {rule.window_s:.2f} s before the press "
            f"(need {rule.min_samples}): is the arm streaming?"
        )
    n = len(window)
    columns = list(zip(*(r.joint_deg for r in window), strict=True))[:5]
    means, stds = [], []
    for j, col in enumerate(columns):
        spread = max(col) - min(col)
        if spread > rule.max_spread_deg:
            raise NotStillError(j, spread, rule.max_spread_deg)
        m = math.fsum(col) / n
        means.append(m)
        stds.append(math.sqrt(math.fsum((v - m) ** 2 for v in col) / max(n - 1, 1)))
    return Insertion(tuple(means), tuple(stds), n, t_press, pedal)


class Collector:
    """Watches readings for pedal presses and averages the still window before each.

    ``feed(reading)`` returns ``None``, an :class:`Insertion`, or raises
    :class:`NotStillError` / :class:`TooFewSamplesError` for a press that
    cannot be used; the collector stays usable after either.
    """

    def __init__(self, rule: StillnessRule | None = None, *, history_s: float = 2.0) -> None:
        self.rule = rule or StillnessRule()
        self._history_s = max(history_s, self.rule.window_s * 2)
        self._buf: deque[ReadingLike] = deque()
        self._buttons = 0

    def reset(self) -> None:
        """Forget the history (after a reconnect, or when a new prompt starts)."""
        self._buf.clear()

    @property
    def buttons(self) -> int:
        return self._buttons

    def feed(self, reading: ReadingLike) -> Insertion | None:
        buf = self._buf
        buf.append(reading)
        while buf and reading.t - buf[0].t > self._history_s:
            buf.popleft()
        pressed = reading.buttons & ~self._buttons
        self._buttons = reading.buttons
        if not pressed:
            return None
        pedal = (pressed & -pressed).bit_length() - 1  # lowest newly pressed bit
        return average_window(list(buf), t_press=reading.t, pedal=pedal, rule=self.rule)

    def insertions(self, readings: Iterable[ReadingLike]) -> Iterator[Insertion | ValueError]:
        """Every press in ``readings``, as an insertion or the error that refused it."""
        for r in readings:
            try:
                ins = self.feed(r)
            except (NotStillError, TooFewSamplesError) as exc:
                yield exc
                continue
            if ins is not None:
                yield ins
