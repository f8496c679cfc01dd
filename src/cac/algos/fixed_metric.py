"""``cac-fixed-metric`` (SPEC §13.2): CAC's reward with a constant metric and no CMG.

r = 1/(1 + δxᵀ(s·I)δx) with s = ``cac.metric_scale`` (or its distance form, as
``cac.reward_form`` says). It has the shape of CAC's reward but no
contraction metric behind it, so CAC beating it is what a learned metric adds; it fits no
dynamics model, so its whole budget goes to rollouts, as for PPO.
"""

from __future__ import annotations

from typing import cast

from cac.algos.ppo import PPOAlgorithm
from cac.certificates.metric import constant_metric
from cac.sim.rewards import MetricReward, RewardFn, RewardForm


class FixedMetricAlgorithm(PPOAlgorithm):
    """PPO on the metric reward of Eq. (10) with M = s·I."""

    config_sections = ("ppo", "cac.metric_scale", "cac.reward_form")

    def reward(self) -> RewardFn:
        metric = constant_metric(self.system.n, self.config.cac.metric_scale)
        return MetricReward(metric, cast(RewardForm, self.config.cac.reward_form))
