"""The solver's public face: solve a session, or fit readings, by one named strategy.

* :func:`calibrate_session` (:mod:`.calibrate`) — a recorded session to a
  :class:`Calibration`: refuses a design that cannot identify its parameters
  (:class:`DesignRefused`), leaves out and names gross errors
  (:mod:`.robust`), fits, and judges the result on held-out data
  (:mod:`.heldout`); only an accepted one should be written.
* :func:`fit` (:mod:`.fit`) — paired readings and articulations to a typed
  :class:`FitResult`, by the strategy :class:`FitOptions` names
  (:class:`Method`: ``SPSA_LM``, the default, is whitened SPSA then least
  squares; ``PAPER`` is the paper's SPSA).
"""

from __future__ import annotations

from idcmm.calibration.solver.calibrate import Calibration, DesignRefused, calibrate_session
from idcmm.calibration.solver.fit import FitOptions, FitResult, Method, fit
from idcmm.calibration.solver.heldout import articulation_spread, validation_errors

__all__ = [
    "Calibration",
    "DesignRefused",
    "FitOptions",
    "FitResult",
    "Method",
    "articulation_spread",
    "calibrate_session",
    "fit",
    "validation_errors",
]
