"""The bench flows' own failures: the flow cannot go on, or the operator stopped it."""

from __future__ import annotations


class GuideError(RuntimeError):
    """The flow cannot go on (no arm, a refused session, a bad option); one line says why."""


class OperatorQuit(GuideError):
    """The operator asked to stop; everything recorded so far is in the session file."""
