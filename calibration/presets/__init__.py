"""Calibration files shipped with idcmm (the paper's Table 1 and Table 2)."""
