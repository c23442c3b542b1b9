"""Simulation: the virtual arm, the virtual operator and the simulated experiment."""
