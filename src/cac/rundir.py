"""The names of the files in a run directory, in one place for its writer and its readers.

A run directory holds::

    config.json        the resolved TrainConfig
    metrics.csv        one row per update (validation MAUC where evaluated)
    checkpoint.pt      the latest resumable state (networks, optimisers, simulator, generators)
    policy.pt          the policy with the best validation-bank MAUC (learned controllers)
    metric.pt          the metric saved with that policy (CAC, C3M)
    dynamics/          the learned model (model-based algorithms, except CAC with
                       ``cac.true_model``; ``cac fit-dynamics`` layout)
    sdc.pt             the state-dependent factorisation (SD-LQR)
    test/              the final evaluation on the test bank (tables, plot)
    eval-BANK/         what ``cac eval`` wrote (tables, plot, summary.json); a perturbed plant
                       gets ``eval-BANK-perturbed-SPEC/``, SPEC the canonical ``--perturb`` text
    summary.json       final figures: test MAUC mean and CI, inference time, budget, wall time

The training loop (:mod:`cac.algos`) writes it; :mod:`cac.runs` reads it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any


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

    def command_evaluation(self, bank: str, perturbation: str = "") -> Path:
        """Where ``cac eval`` writes an evaluation on ``bank`` under ``perturbation``.

        ``eval-BANK/`` on the nominal plant (``perturbation`` empty), else
        ``eval-BANK-perturbed-SPEC/``: never the ``test/`` that training wrote, and one folder
        per perturbation.
        """
        return self.root / (f"eval-{bank}" + (f"-perturbed-{perturbation}" if perturbation else ""))


def read_json(path: Path) -> Any:
    """A JSON file of a run directory; an error naming the file if it is not valid JSON."""
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path} is not valid JSON ({e})") from None


OWN_FILES = (".lock",)
"""Bookkeeping files of the writer, not results."""


def is_own_file(name: str) -> bool:
    """The lock, or a temporary file of an atomic write (``.NAME.XXXX.tmp``)."""
    return name in OWN_FILES or (name.startswith(".") and name.endswith(".tmp"))


def user_files(root: Path) -> str:
    """The files of ``root`` that are not the writer's bookkeeping, the first five named.

    Empty when there are none (or ``root`` does not exist); used in the refusals to write into
    a directory that holds something of the user's.
    """
    if not root.is_dir():
        return ""
    held = sorted(p.name for p in root.iterdir() if not is_own_file(p.name))
    return ", ".join(held[:5]) + (", …" if len(held) > 5 else "")


class RunLock:
    """One writer per run directory: an exclusive ``flock`` on ``ROOT/.lock``.

    The operating system releases it when the holder exits, however it exits, so a killed run
    never leaves a stale lock behind. A ``shared`` lock (``cac eval`` writing its own folder)
    may be held by several processes at once, never while a writer holds the exclusive one.
    """

    def __init__(self, root: str | Path, shared: bool = False) -> None:
        self.path = Path(root) / ".lock"
        self.shared = shared
        self._file: IO[str] | None = None

    def acquire(self) -> RunLock:
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        handle = open(self.path, "a+")  # held until release()
        try:
            fcntl.flock(handle, (fcntl.LOCK_SH if self.shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip()
            handle.close()
            by = f"pid {holder}" if holder else "an evaluation"
            raise RuntimeError(
                f"{self.path.parent} is being written by another process ({by}); "
                "one writer per run directory"
            ) from None
        # The writer's pid, for the message above. A reader leaves none, and clears any a
        # killed writer left: no writer holds the lock while a reader does.
        handle.seek(0)
        handle.truncate()
        if not self.shared:
            handle.write(f"{os.getpid()}\n")
        handle.flush()
        self._file = handle
        return self

    def release(self) -> None:
        if self._file is not None:
            if not self.shared:
                self._file.truncate(0)  # no writer now
            self._file.close()  # closing the descriptor drops the flock
            self._file = None

    @property
    def held(self) -> bool:
        return self._file is not None
