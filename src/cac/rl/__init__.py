"""The one PPO core shared by the PPO baseline and CAC (SPEC §8)."""
