"""The tracking rewards of SPEC §5, the only place they are defined.

A reward function maps the new state x: (N, n) and its tracking error δx = x − x*: (N, n)
(wrapped angles already wrapped) to a reward (N,).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import torch
from torch import Tensor

RewardFn = Callable[[Tensor, Tensor], Tensor]
"""(x: (N, n), δx: (N, n)) → r: (N,)."""
RewardForm = Literal["squared", "distance"]
REWARD_FORMS = ("squared", "distance")


def tracking_reward(x: Tensor, error: Tensor) -> Tensor:
    """PPO baseline reward r = 1 / (1 + ‖x − x*‖₂)."""
    # sqrt of a sum of squares: on CPU about twice as fast as vector_norm for small n.
    return torch.reciprocal(1.0 + torch.sqrt((error * error).sum(dim=-1)))


def metric_reward_from(error: Tensor, M: Tensor, form: RewardForm = "squared") -> Tensor:
    """CAC reward r = 1 / (1 + δxᵀ M δx) (Eq. 10, without the entropy term). M: (N, n, n).

    ``form="distance"`` uses the Riemannian distance of the straight line instead,
    r = 1 / (1 + √(δxᵀ M δx)): Theorem 1 holds for it too, and unlike the squared form its slope
    at δx = 0 is not zero, which matters where the initial errors are small (SPEC §13.1).
    """
    quad = torch.einsum("ni,nij,nj->n", error, M, error)
    if form == "distance":
        quad = torch.sqrt(quad.clamp_min(0.0))
    return 1.0 / (1.0 + quad)


def normalise_trace(M: Tensor, trace: float) -> Tensor:
    """M̄ = M · (trace / tr M): (N, n, n), the metric with its scale fixed (SPEC §13.1).

    Eq. (3)–(5) hold for c·M whenever they hold for M, so the CMG's losses leave the scale of
    M free; fixing the trace makes the reward depend on the metric's shape alone.
    """
    return M * (trace / torch.diagonal(M, dim1=-2, dim2=-1).sum(-1))[:, None, None]


class MetricReward:
    """Eq. (10) with M(x) from a frozen metric, evaluated without gradient.

    ``metric`` maps x: (N, n) to M: (N, n, n) (for CAC, the inverse of the CMG mean W).
    """

    def __init__(self, metric: Callable[[Tensor], Tensor], form: RewardForm = "squared") -> None:
        self.metric, self.form = metric, form

    def __call__(self, x: Tensor, error: Tensor) -> Tensor:
        with torch.no_grad():
            return metric_reward_from(error, self.metric(x), self.form)
