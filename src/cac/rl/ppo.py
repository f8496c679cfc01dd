"""Proximal policy optimisation over the batched simulator (SPEC §8; paper Table 2).

One implementation, used unchanged by the PPO baseline and by CAC: they differ only in the
environment's reward function (and CAC's metric updates between PPO updates).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple, cast

import torch
from torch import Tensor, nn

from cac.models.policy import Critic, FeedbackPolicy, GaussianPolicy
from cac.rl.gae import gae
from cac.rl.storage import Rollout, RolloutBuffer
from cac.sim.tracking import Observation, TrackingEnv


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyper-parameters; the defaults are the paper's (Table 2) except the batch shape."""

    num_envs: int = 256
    """Environments stepped together (N)."""
    rollout_steps: int = 64
    """Steps per environment per update (T); one update sees N·T transitions."""
    minibatch_size: int = 4096
    """Transitions per gradient step (capped at N·T)."""
    epochs: int = 10
    """K epochs over each rollout (stopped early at ``target_kl``)."""
    lr_actor: float = 3e-4
    """Adam learning rate of the policy."""
    lr_critic: float = 1e-3
    """Adam learning rate of the critic V."""
    gamma: float = 0.99
    """Discount factor γ."""
    gae_lambda: float = 0.95
    """λ of generalised advantage estimation."""
    clip: float = 0.2
    """ε of the clipped surrogate: the ratio π/π_old is clipped to [1 − ε, 1 + ε]."""
    target_kl: float = 0.03
    """Stop the epochs of an update once the approximate KL to the old policy exceeds this."""
    entropy_coef: float = 1e-2
    """β_π of the policy entropy bonus."""
    max_grad_norm: float = 0.5
    """Gradients of the policy and of the critic are each clipped to this global norm."""
    actor_hidden: tuple[int, ...] = (64, 64)
    """Hidden layers of the policy mean μ (Tanh)."""
    critic_hidden: tuple[int, ...] = (128, 128)
    """Hidden layers of the critic V (Tanh)."""
    init_std: float = 0.3
    """Initial policy std as a fraction of U's half-width."""

    def __post_init__(self) -> None:
        for name in ("num_envs", "rollout_steps", "minibatch_size", "epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"ppo.{name} must be at least 1, got {getattr(self, name)}")
        for name in ("lr_actor", "lr_critic", "clip", "target_kl", "max_grad_norm", "init_std"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ppo.{name} must be positive, got {getattr(self, name)}")
        for name in ("gamma", "gae_lambda"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"ppo.{name} must lie in [0, 1], got {getattr(self, name)}")
        if not self.entropy_coef >= 0:
            raise ValueError(f"ppo.entropy_coef must be non-negative, got {self.entropy_coef}")


def _gaussian_log_prob(actions: Tensor, mean: Tensor, log_std: Tensor) -> Tensor:
    """Σⱼ log N(aⱼ; μⱼ, σⱼ²) over the last axis."""
    z = (actions - mean) / log_std.exp()
    return (-0.5 * z * z - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def _gaussian_entropy(log_std: Tensor) -> Tensor:
    return (log_std + 0.5 * (1 + math.log(2 * math.pi))).sum(-1)


def collect(
    env: TrackingEnv,
    policy: FeedbackPolicy,
    buffer: RolloutBuffer,
    generator: torch.Generator,
) -> Rollout:
    """Fill ``buffer`` with T steps of every environment, sampling δu ~ π(· | obs)."""
    obs = env.observation()
    with torch.no_grad():
        std = policy.std()
        log_std = std.log()
        for t in range(buffer.capacity):
            mean = policy.mean(*obs)
            action = mean + std * torch.randn(mean.shape, generator=generator)
            log_prob = _gaussian_log_prob(action, mean, log_std)
            out = env.step(action)
            buffer.store(
                t, obs, out.final_obs, action, log_prob, out.reward, out.terminated, out.truncated
            )
            obs = out.obs
    return buffer.rollout()


def flatten(obs: Observation) -> Observation:
    """(T, N, ·) fields → (T·N, ·)."""
    return Observation(*(f.reshape(-1, f.shape[-1]) for f in obs))


class PPOLosses(NamedTuple):
    policy: Tensor
    """Clipped surrogate, to minimise."""
    value: Tensor
    """½·MSE of V against the GAE returns."""
    entropy: Tensor
    """Mean policy entropy."""
    approx_kl: Tensor
    """E[(ρ − 1) − log ρ], ρ = π/π_old (no gradient)."""
    clip_fraction: Tensor
    """Fraction of samples with |ρ − 1| > clip (no gradient)."""


def ppo_losses(
    policy: GaussianPolicy,
    critic: Critic,
    obs: Observation,
    actions: Tensor,
    old_log_probs: Tensor,
    advantages: Tensor,
    returns: Tensor,
    clip: float,
) -> PPOLosses:
    """The PPO losses on a flat minibatch (obs fields (B, ·), the rest (B,) or (B, m))."""
    mean = policy.mean(*obs)
    log_std = policy.std().log()
    log_probs = _gaussian_log_prob(actions, mean, log_std)
    log_ratio = log_probs - old_log_probs
    ratio = log_ratio.exp()
    surrogate = torch.minimum(ratio * advantages, ratio.clamp(1 - clip, 1 + clip) * advantages)
    value = 0.5 * (critic(obs) - returns).pow(2).mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - log_ratio).mean()
        clip_fraction = ((ratio - 1).abs() > clip).float().mean()
    return PPOLosses(-surrogate.mean(), value, _gaussian_entropy(log_std), approx_kl, clip_fraction)


class PPO:
    """Actor, critic and their optimisers, updated from rollouts of the batched simulator."""

    def __init__(self, policy: GaussianPolicy, critic: Critic, config: PPOConfig) -> None:
        self.policy, self.critic, self.config = policy, critic, config
        self.actor_optimiser = torch.optim.Adam(policy.parameters(), lr=config.lr_actor)
        self.critic_optimiser = torch.optim.Adam(critic.parameters(), lr=config.lr_critic)

    def advantages(self, rollout: Rollout) -> tuple[Tensor, Tensor]:
        """GAE advantages and returns (T, N) under the current critic."""
        T, N = rollout.rewards.shape
        with torch.no_grad():
            values = self.critic(flatten(rollout.obs)).reshape(T, N)
            next_values = self.critic(flatten(rollout.final_obs)).reshape(T, N)
        c = self.config
        advantages, returns = gae(
            rollout.rewards,
            values,
            next_values,
            rollout.terminated,
            rollout.done,
            c.gamma,
            c.gae_lambda,
        )
        return advantages, returns

    def update(self, rollout: Rollout, generator: torch.Generator) -> dict[str, float]:
        """K epochs of minibatch steps on ``rollout``; stops early past the target KL."""
        c = self.config
        advantages, returns = self.advantages(rollout)
        obs = flatten(rollout.obs)
        actions = rollout.actions.reshape(-1, rollout.actions.shape[-1])
        old_log_probs = rollout.log_probs.reshape(-1)
        advantages, returns = advantages.reshape(-1), returns.reshape(-1)
        size = old_log_probs.shape[0]
        batch = min(c.minibatch_size, size)
        totals = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0}
        totals["clip_fraction"] = 0.0
        steps, stopped = 0, False
        for _ in range(c.epochs):
            order = torch.randperm(size, generator=generator)
            for start in range(0, size - batch + 1, batch):
                idx = order[start : start + batch]
                adv = advantages[idx]
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                mb_obs = Observation(*(f[idx] for f in obs))
                losses = ppo_losses(
                    self.policy,
                    self.critic,
                    mb_obs,
                    actions[idx],
                    old_log_probs[idx],
                    adv,
                    returns[idx],
                    c.clip,
                )
                if float(losses.approx_kl) > c.target_kl:
                    stopped = True
                    break
                actor_loss = losses.policy - c.entropy_coef * losses.entropy
                self.actor_optimiser.zero_grad(set_to_none=True)
                self.critic_optimiser.zero_grad(set_to_none=True)
                (actor_loss + losses.value).backward()
                nn.utils.clip_grad_norm_(self.policy.parameters(), c.max_grad_norm)
                nn.utils.clip_grad_norm_(self.critic.parameters(), c.max_grad_norm)
                self.actor_optimiser.step()
                self.critic_optimiser.step()
                steps += 1
                for name, value in zip(
                    ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction"),
                    losses,
                    strict=True,
                ):
                    totals[name] += float(value.detach())
            if stopped:
                break
        stats = {name: value / max(steps, 1) for name, value in totals.items()}
        stats.update(minibatch_steps=float(steps), kl_stopped=float(stopped))
        stats["explained_variance"] = _explained_variance(self, rollout, returns)
        return stats

    def state_dict(self) -> dict[str, object]:
        return {
            "policy": self.policy.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_optimiser": self.actor_optimiser.state_dict(),
            "critic_optimiser": self.critic_optimiser.state_dict(),
        }

    def load_state_dict(self, state: dict[str, object]) -> None:
        # Each entry is the state dict that :meth:`state_dict` wrote for it.
        self.policy.load_state_dict(cast(dict[str, Any], state["policy"]))
        self.critic.load_state_dict(cast(dict[str, Any], state["critic"]))
        self.actor_optimiser.load_state_dict(cast(dict[str, Any], state["actor_optimiser"]))
        self.critic_optimiser.load_state_dict(cast(dict[str, Any], state["critic_optimiser"]))


def _explained_variance(ppo: PPO, rollout: Rollout, returns: Tensor) -> float:
    """1 − Var[R − V] / Var[R] of the updated critic on the rollout."""
    with torch.no_grad():
        values = ppo.critic(flatten(rollout.obs))
    var = returns.var()
    return float(1 - (returns - values).var() / var) if var > 0 else float("nan")
