"""idcmm.calibration: kinematic model, calibration and session files, simulator, solvers."""
