"""Fixed evaluation banks (SPEC §10, §13.3).

=============  ==========================  ==============================================
bank           references × initial errors  use
=============  ==========================  ==============================================
``test``       100 × 10                    the final score of every run (never for training)
``validation``  20 × 5                     checkpoint selection only
``paper``       10 × 10                    the paper's protocol (the first round's test bank)
``patterns``    60 × 5                     TurtleBot3: hand-made (v, ω) patterns, mixed
=============  ==========================  ==============================================

Each bank is drawn from its own seed above the range allowed for runs (``MAX_SEED``), so no
training run can draw the same references or errors. ``paper`` keeps the seed of the first
round's 10 × 10 test bank, so figures reported on it before stay comparable.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import torch
from torch import Tensor

from cac.sim.references import ReferenceBank, mixed_pattern_references, sample_references, uniform
from cac.sim.tracking import MAX_SEED
from cac.systems.base import ControlAffineSystem


@dataclass(frozen=True)
class BankShape:
    references: int
    errors: int
    seed_key: str
    """What the bank's seed is derived from (with the system's name)."""


BANKS: dict[str, BankShape] = {
    "test": BankShape(100, 10, "test-100x10"),
    "validation": BankShape(20, 5, "validation-20x5"),
    "paper": BankShape(10, 10, "test"),
    "patterns": BankShape(60, 5, "patterns-60x5"),
}
SPLITS = tuple(BANKS)


def bank_seed(system_name: str, split: str) -> int:
    """The fixed seed of a system's bank: above MAX_SEED, distinct per system and split."""
    if split not in BANKS:
        raise ValueError(f"unknown bank {split!r}; choose one of: {', '.join(SPLITS)}")
    return MAX_SEED + 1 + zlib.crc32(f"{system_name}/{BANKS[split].seed_key}".encode())


@dataclass(frozen=True)
class EvalBank:
    """Episodes (reference, initial error) of one evaluation split."""

    system: str
    split: str
    references: ReferenceBank
    """The distinct references, R of them."""
    ref_index: Tensor
    """(E,) long: the reference of each episode."""
    x_err: Tensor
    """(E, n): the initial error xₑ₀ of each episode."""

    @property
    def episodes(self) -> int:
        return self.ref_index.shape[0]


def make_bank(
    system: ControlAffineSystem,
    split: str = "test",
    references: int | None = None,
    errors: int | None = None,
) -> EvalBank:
    """The ``split`` bank of ``system`` (its shape from :data:`BANKS` unless given), always the
    same; episode e runs reference e // errors from initial error e."""
    seed = bank_seed(system.name, split)
    shape = BANKS[split]
    references = shape.references if references is None else references
    errors = shape.errors if errors is None else errors
    if references < 1 or errors < 1:
        raise ValueError("a bank needs at least one reference and one initial error")
    generator = torch.Generator().manual_seed(seed)
    if split == "patterns":
        refs = mixed_pattern_references(system, references, generator)
    else:
        refs = sample_references(system, references, generator)
    ref_index = torch.arange(references).repeat_interleave(errors)
    x_err = uniform(system.xe_min, system.xe_max, references * errors, generator)
    return EvalBank(system.name, split, refs, ref_index, x_err)
