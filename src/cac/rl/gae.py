"""Generalised advantage estimation over (T, N) rollouts."""

from __future__ import annotations

import torch
from torch import Tensor


def gae(
    rewards: Tensor,
    values: Tensor,
    next_values: Tensor,
    terminated: Tensor,
    done: Tensor,
    gamma: float,
    lam: float,
) -> tuple[Tensor, Tensor]:
    """Advantages and returns, all (T, N).

    ``next_values[t]`` is V of the state step t reached (before any reset): bootstrapped for a
    truncated episode, ignored for a terminated one. ``done`` = terminated or truncated cuts the
    recursion, so advantages never leak across an automatic reset:

        δₜ = rₜ + γ(1 − terminatedₜ)V(s′ₜ) − V(sₜ),   Aₜ = δₜ + γλ(1 − doneₜ)Aₜ₊₁.
    """
    if not (rewards.shape == values.shape == next_values.shape == terminated.shape == done.shape):
        raise ValueError("rewards, values, next_values, terminated and done must share (T, N)")
    not_terminated = (~terminated).to(rewards.dtype)
    not_done = (~done).to(rewards.dtype)
    deltas = rewards + gamma * not_terminated * next_values - values
    advantages = torch.empty_like(rewards)
    running = torch.zeros_like(rewards[0])
    for t in range(rewards.shape[0] - 1, -1, -1):
        running = deltas[t] + gamma * lam * not_done[t] * running
        advantages[t] = running
    return advantages, advantages + values
