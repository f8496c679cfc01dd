"""Fixed evaluation banks: 10 references × 10 initial errors per system and split (SPEC §10).

Each bank is drawn from its own seed above the range allowed for runs (``MAX_SEED``), so no
training run can draw the same references or errors; the test bank is never used for training
or model selection, the validation bank only for checkpoint selection.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import torch
from torch import Tensor

from cac.sim.references import ReferenceBank, sample_references, uniform
from cac.sim.tracking import MAX_SEED
from cac.systems.base import ControlAffineSystem

SPLITS = ("test", "validation")


def bank_seed(system_name: str, split: str) -> int:
    """The fixed seed of a system's bank: above MAX_SEED, distinct per system and split."""
    if split not in SPLITS:
        raise ValueError(f"unknown bank {split!r}; choose one of: {', '.join(SPLITS)}")
    return MAX_SEED + 1 + zlib.crc32(f"{system_name}/{split}".encode())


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
    system: ControlAffineSystem, split: str = "test", references: int = 10, errors: int = 10
) -> EvalBank:
    """The ``split`` bank of ``system``: ``references`` × ``errors`` episodes, always the same."""
    if references < 1 or errors < 1:
        raise ValueError("a bank needs at least one reference and one initial error")
    generator = torch.Generator().manual_seed(bank_seed(system.name, split))
    refs = sample_references(system, references, generator)
    ref_index = torch.arange(references).repeat_interleave(errors)
    x_err = uniform(system.xe_min, system.xe_max, references * errors, generator)
    return EvalBank(system.name, split, refs, ref_index, x_err)
