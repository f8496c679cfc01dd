"""The controller interface of the evaluation harness, and the controllers that need no training.

Every controller, learned or not, returns δu and is applied as u = clip_U(u* + δu): the
feedforward u* is added once, by the simulator (SPEC §1).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from cac.sim.tracking import Observation
from cac.systems.base import ControlAffineSystem


@runtime_checkable
class Controller(Protocol):
    """Maps a batched observation to the feedback correction δu: (N, m)."""

    def __call__(self, obs: Observation) -> Tensor: ...


class OpenLoop:
    """δu = 0: the reference control alone."""

    def __init__(self, m: int) -> None:
        self.m = m

    def __call__(self, obs: Observation) -> Tensor:
        return torch.zeros(obs.x.shape[0], self.m, dtype=obs.x.dtype)


_BUILTIN: dict[str, Callable[[ControlAffineSystem], Controller]] = {
    "open-loop": lambda system: OpenLoop(system.m),
}


def make_controller(name: str, system: ControlAffineSystem) -> Controller:
    """The built-in controller ``name`` for ``system``."""
    if name not in _BUILTIN:
        raise ValueError(f"unknown controller {name!r}; choose one of: {', '.join(_BUILTIN)}")
    return _BUILTIN[name](system)
