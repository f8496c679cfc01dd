"""Rollout storage shaped (T, N, …) over the batched simulator."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from cac.sim.tracking import Observation


class Rollout(NamedTuple):
    """T steps of N environments."""

    obs: Observation
    """Fields (T, N, ·): the observations the actions were taken in."""
    final_obs: Observation
    """Fields (T, N, ·): the observations each step reached, before any reset."""
    actions: Tensor
    """δu: (T, N, m)."""
    log_probs: Tensor
    """log π(δu | obs): (T, N)."""
    rewards: Tensor
    """(T, N)."""
    terminated: Tensor
    """(T, N) bool."""
    truncated: Tensor
    """(T, N) bool."""

    @property
    def done(self) -> Tensor:
        return self.terminated | self.truncated

    @property
    def steps(self) -> int:
        """Simulated env-steps held: T·N."""
        return self.rewards.numel()


class RolloutBuffer:
    """Preallocated (T, N, …) tensors filled step by step, then read as a :class:`Rollout`."""

    def __init__(self, steps: int, num_envs: int, n: int, m: int) -> None:
        T, N = steps, num_envs

        def fields() -> Observation:
            return Observation(
                torch.zeros(T, N, n),
                torch.zeros(T, N, n),
                torch.zeros(T, N, m),
                torch.zeros(T, N, 1),
            )

        self.obs, self.final_obs = fields(), fields()
        self.actions = torch.zeros(T, N, m)
        self.log_probs = torch.zeros(T, N)
        self.rewards = torch.zeros(T, N)
        self.terminated = torch.zeros(T, N, dtype=torch.bool)
        self.truncated = torch.zeros(T, N, dtype=torch.bool)
        self.capacity = T

    def store(
        self,
        t: int,
        obs: Observation,
        final_obs: Observation,
        action: Tensor,
        log_prob: Tensor,
        reward: Tensor,
        terminated: Tensor,
        truncated: Tensor,
    ) -> None:
        for dst, src in zip(self.obs, obs, strict=True):
            dst[t] = src
        for dst, src in zip(self.final_obs, final_obs, strict=True):
            dst[t] = src
        self.actions[t] = action
        self.log_probs[t] = log_prob
        self.rewards[t] = reward
        self.terminated[t] = terminated
        self.truncated[t] = truncated

    def rollout(self) -> Rollout:
        return Rollout(
            self.obs,
            self.final_obs,
            self.actions,
            self.log_probs,
            self.rewards,
            self.terminated,
            self.truncated,
        )
