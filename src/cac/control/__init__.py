"""Model-based controllers: Riccati gains and LQR on the learned model (SPEC §9)."""
