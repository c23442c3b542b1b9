"""Deciding PASS or FAIL from a figure, its expanded uncertainty and an MPE (after ISO 14253-1).

A measured figure (a length error, an articulation's deviation) is compared
with its maximum permissible error by a *decision rule*, which the report
names, because the same figure can pass under one and fail under another:

* ``simple`` (simple acceptance, ISO 14253-5 / ASME B89.7.3.1's "simple"):
  the figure itself within the MPE, ``|E| ≤ MPE``; its uncertainty is not
  counted, so a figure just inside the MPE passes even when the arm may well
  be just outside;
* ``guarded`` (guarded acceptance, ISO 14253-1's rule for proving
  conformance): PASS when the figure plus its expanded uncertainty is within
  the MPE, ``|E| + U ≤ MPE`` with ``U = k·u``, ``k = 2`` (it then holds at
  about 97.7 % one-sided confidence for a normal error); FAIL when some
  figure is out even less its U, ``|E| − U > MPE`` (non-conformance proven);
  else INDETERMINATE: the figures lie in the uncertainty zone about the MPE
  and prove neither. A figure whose ``U`` is not known cannot be decided
  (``None``, "no U").

Comparisons forgive the last bits of floating point (1 nm).
"""

from __future__ import annotations

from collections.abc import Sequence
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

#: What a comparison forgives of floating point (mm).
TOLERANCE_MM = 1e-6


class Conformance(StrEnum):
    """A decision's outcome: proven in, proven (or, simple, found) out, or neither."""

    PASS = "pass"
    FAIL = "fail"
    INDETERMINATE = "indeterminate"


def worst(outcomes: Sequence[Conformance | None]) -> Conformance | None:
    """The combined outcome of several tests: any FAIL, else any INDETERMINATE, else PASS."""
    given = [o for o in outcomes if o is not None]
    for o in (Conformance.FAIL, Conformance.INDETERMINATE):
        if o in given:
            return o
    return Conformance.PASS if given else None


class DecisionRule(StrEnum):
    """How a figure and its uncertainty decide conformance (see the module docstring)."""

    SIMPLE = "simple"
    GUARDED = "guarded"

    @property
    def text(self) -> str:
        """One line for a report: the rule and what it compares."""
        return RULE_TEXT[self]


RULE_TEXT = {
    DecisionRule.SIMPLE: (
        "simple acceptance: the figure within the MPE, its uncertainty not counted"
    ),
    DecisionRule.GUARDED: (
        "guarded acceptance (ISO 14253-1): the figure plus its expanded uncertainty "
        "U (k = 2) within the MPE"
    ),
}

#: The rule ``idcmmd verify`` decides by unless told: ISO 14253-1's for proving
#: conformance, so that a PASS says the arm is within its MPE, not only its readings.
DEFAULT_DECISION_RULE = DecisionRule.GUARDED


def decide(
    figures_mm: ArrayLike, expanded_mm: ArrayLike | None, mpe_mm: float, rule: DecisionRule
) -> Conformance | None:
    """The figures' outcome under ``rule``; ``None`` when guarded and no U is known.

    ``figures_mm`` are magnitudes (``|E|``, ``δ``), ``expanded_mm`` their
    expanded uncertainties (same shape), ``None`` when the model states none.
    """
    value = np.asarray(figures_mm, dtype=np.float64)
    limit = mpe_mm + TOLERANCE_MM
    if rule is DecisionRule.SIMPLE:
        return Conformance.PASS if bool(np.all(value <= limit)) else Conformance.FAIL
    if expanded_mm is None:
        return None
    u = np.broadcast_to(np.asarray(expanded_mm, dtype=np.float64), value.shape)
    if bool(np.all(value + u <= limit)):
        return Conformance.PASS
    if bool(np.any(value - u > limit)):
        return Conformance.FAIL
    return Conformance.INDETERMINATE


def margin_mm(
    figures_mm: ArrayLike, expanded_mm: ArrayLike | None, mpe_mm: float, rule: DecisionRule
) -> float | None:
    """How far the worst figure (plus its U, when guarded) stays inside the MPE (negative: out)."""
    value = np.asarray(figures_mm, dtype=np.float64)
    if rule is DecisionRule.GUARDED:
        if expanded_mm is None:
            return None
        value = value + np.asarray(expanded_mm, dtype=np.float64)
    return float(mpe_mm - np.max(value))


def decided_json(
    figures: ArrayLike,
    expanded: ArrayLike | None,
    mpe: float | None,
    rule: DecisionRule,
) -> dict[str, Any]:
    """A test's MPE, rule, margin and outcome, for its JSON."""
    decision = None if mpe is None else decide(figures, expanded, mpe, rule)
    return {
        "mpe_mm": mpe,
        "decision_rule": str(rule),
        "margin_mm": None if mpe is None else margin_mm(figures, expanded, mpe, rule),
        "passed": None if decision is None else decision is Conformance.PASS,
        "decision": None if decision is None else str(decision),
    }
