"""Batched tracking simulator, reference trajectories and gymnasium adapters."""
