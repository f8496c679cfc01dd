"""Sweeps over (system, method, seed) and the report built from their run directories."""
