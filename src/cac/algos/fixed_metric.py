"""``cac-fixed-metric`` (SPEC §13.2): CAC's reward with a constant metric and no CMG.

r = 1/(1 + δxᵀ(s·I)δx) with s = ``cac.metric_scale`` (or its distance form, as
``cac.reward_form`` says); with ``cac.metric_weights`` the constant metric is that diagonal
rescaled to the same trace n·s. It has the shape of CAC's reward but no
contraction metric behind it, so CAC beating it is what a learned metric adds; it fits no
dynamics model, so its whole budget goes to rollouts, as for PPO.
"""

from __future__ import annotations

from typing import cast

import torch

from cac.algos.base import Generators
from cac.algos.config import TrainConfig
from cac.algos.ppo import PPOAlgorithm
from cac.certificates.metric import constant_metric, diagonal_metric
from cac.sim.rewards import MetricReward, RewardFn, RewardForm
from cac.systems.base import ControlAffineSystem


class FixedMetricAlgorithm(PPOAlgorithm):
    """PPO on the metric reward of Eq. (10) with M = s·I (or a constant diagonal M)."""

    config_sections = ("ppo", "cac.metric_scale", "cac.metric_weights", "cac.reward_form")

    def __init__(
        self, config: TrainConfig, system: ControlAffineSystem, generators: Generators
    ) -> None:
        weights = config.cac.metric_weights
        if weights and len(weights) != system.n:
            raise ValueError(
                f"cac.metric_weights needs one weight per state coordinate of {system.name} "
                f"({system.n}: {', '.join(system.spec.state_names)}), got {len(weights)}"
            )
        super().__init__(config, system, generators)

    def reward(self) -> RewardFn:
        c, n = self.config.cac, self.system.n
        if c.metric_weights:
            weights = torch.tensor(c.metric_weights, dtype=torch.float64)
            metric = diagonal_metric(weights * (n * c.metric_scale / weights.sum()))
        else:
            metric = constant_metric(n, c.metric_scale)
        return MetricReward(metric, cast(RewardForm, c.reward_form))
