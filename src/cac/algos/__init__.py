"""Training procedures: one config dataclass and one entry point per algorithm."""
