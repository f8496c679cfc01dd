"""The tracking rewards of SPEC §5, the only place they are defined.

A reward function maps the new state x: (N, n) and its tracking error δx = x − x*: (N, n)
(wrapped angles already wrapped) to a reward (N,).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

RewardFn = Callable[[Tensor, Tensor], Tensor]
"""(x: (N, n), δx: (N, n)) → r: (N,)."""


def tracking_reward(x: Tensor, error: Tensor) -> Tensor:
    """PPO baseline reward r = 1 / (1 + ‖x − x*‖₂)."""
    # sqrt of a sum of squares: on CPU about twice as fast as vector_norm for small n.
    return torch.reciprocal(1.0 + torch.sqrt((error * error).sum(dim=-1)))


def metric_reward_from(error: Tensor, M: Tensor) -> Tensor:
    """CAC reward r = 1 / (1 + δxᵀ M δx) (Eq. 10, without the entropy term). M: (N, n, n)."""
    quad = torch.einsum("ni,nij,nj->n", error, M, error)
    return 1.0 / (1.0 + quad)


class MetricReward:
    """Eq. (10) with M(x) from a frozen metric, evaluated without gradient.

    ``metric`` maps x: (N, n) to M: (N, n, n) (for CAC, the inverse of the CMG mean W).
    """

    def __init__(self, metric: Callable[[Tensor], Tensor]) -> None:
        self.metric = metric

    def __call__(self, x: Tensor, error: Tensor) -> Tensor:
        with torch.no_grad():
            return metric_reward_from(error, self.metric(x))
