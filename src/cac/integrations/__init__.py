"""Bridges to other RL libraries; each module needs its own extra (``sb3``: Stable-Baselines3)."""
