"""The names of the files in a run directory, in one place for its writer and its readers.

A run directory holds::

    config.json        the resolved TrainConfig
    metrics.csv        one row per update (validation MAUC where evaluated)
    checkpoint.pt      the latest resumable state (networks, optimisers, simulator, generators)
    policy.pt          the policy with the best validation-bank MAUC (learned controllers)
    metric.pt          the metric saved with that policy (CAC, C3M)
    dynamics/          the learned model (model-based algorithms; ``cac fit-dynamics`` layout)
    sdc.pt             the state-dependent factorisation (SD-LQR)
    test/              the final evaluation on the test bank (tables, plot)
    summary.json       final figures: test MAUC mean and CI, inference time, budget, wall time

The training loop (:mod:`cac.algos`) writes it; :mod:`cac.runs` reads it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class RunPaths:
    """Every path of the run directory ``root``."""

    root: Path

    @classmethod
    def of(cls, root: str | Path) -> RunPaths:
        return cls(Path(root))

    @property
    def config(self) -> Path:
        return self.root / "config.json"

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.csv"

    @property
    def checkpoint(self) -> Path:
        return self.root / "checkpoint.pt"

    @property
    def policy(self) -> Path:
        return self.root / "policy.pt"

    @property
    def metric(self) -> Path:
        return self.root / "metric.pt"

    @property
    def dynamics(self) -> Path:
        return self.root / "dynamics"

    @property
    def sdc(self) -> Path:
        return self.root / "sdc.pt"

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"

    @property
    def tensorboard(self) -> Path:
        return self.root / "tensorboard"

    def evaluation(self, bank: str) -> Path:
        """Where the tables and plot of an evaluation on ``bank`` go (``test/`` at the end)."""
        return self.root / bank
