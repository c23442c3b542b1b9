"""The arm simulator: a virtual arm and fixture that produce calibration sessions.

Work in progress: see the module contract in the project notes.
"""

from __future__ import annotations

from .joint_sources import DemoArm

#: Per-insertion joint-reading noise of the paper preset (degrees).
PAPER_NOISE_DEG = 0.004

__all__ = ["PAPER_NOISE_DEG", "DemoArm"]
