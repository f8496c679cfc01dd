"""Multi-layer perceptrons."""

from __future__ import annotations

import itertools
from collections.abc import Sequence

from torch import nn


def check_widths(name: str, hidden: Sequence[int]) -> None:
    """Refuse hidden layer widths that are not positive integers, naming the config field."""
    for width in hidden:
        if isinstance(width, bool) or not isinstance(width, int) or width < 1:
            raise ValueError(f"{name} must hold positive integers (layer widths), got {hidden}")


def mlp(
    inputs: int, hidden: Sequence[int], outputs: int, activation: type[nn.Module] = nn.Tanh
) -> nn.Sequential:
    """inputs → hidden[0] → … → outputs, ``activation`` between layers, linear output."""
    sizes = [inputs, *hidden]
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(sizes):
        layers += [nn.Linear(a, b), activation()]
    layers.append(nn.Linear(sizes[-1], outputs))
    return nn.Sequential(*layers)
