"""Planners: where the fixture goes, which articulations to take, which design to run."""
