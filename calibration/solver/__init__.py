"""Solvers: the fixture costs, the weighted problem, identifiability, SPSA, the fit, reports."""
