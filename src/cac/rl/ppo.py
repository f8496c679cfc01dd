"""Proximal policy optimisation over the batched simulator (SPEC §8; paper Table 2).

One implementation, used unchanged by the PPO baseline and by CAC: they differ only in the
reward function (and CAC's metric updates between PPO updates). It trains S seeds at once
(issue 14): :func:`collect` steps S·N environments, seed s's policy acting in environments
[sN, (s+1)N), and :func:`ppo_update` updates S learners of one :class:`LearnerStack` in one
batched pass, each with its own minibatches, KL early stop, gradient clipping and Adam state.
A single run is the case S = 1.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, cast

import torch
from torch import Tensor

from cac.models.mlp import check_widths
from cac.models.policy import Critic, FeedbackPolicy, GaussianPolicy
from cac.rl.gae import gae
from cac.rl.stack import LearnerStack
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
    bound_mean: bool = False
    """Squash the policy's mean command into U (:meth:`cac.models.policy.GaussianPolicy.output`);
    the samples stay unbounded Gaussian around it and the plant still clips them (SPEC §5)."""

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
        check_widths("ppo.actor_hidden", self.actor_hidden)
        check_widths("ppo.critic_hidden", self.critic_hidden)

    def check_minibatches(self) -> None:
        """Refuse a batch geometry the PPO update cannot use whole: every transition takes part
        in every epoch, and a minibatch's advantages need a spread to be normalised. Checked
        for the algorithms that update with PPO (collecting alone, as C3M does, needs none)."""
        size = self.num_envs * self.rollout_steps
        batch = min(self.minibatch_size, size)
        if batch < 2:
            raise ValueError(
                f"a minibatch needs at least 2 transitions to normalise its advantages; got "
                f"ppo.minibatch_size={self.minibatch_size} of ppo.num_envs × ppo.rollout_steps "
                f"= {size}"
            )
        if size % batch:
            raise ValueError(
                f"ppo.minibatch_size={self.minibatch_size} does not divide the "
                f"{size} transitions of a rollout (ppo.num_envs × ppo.rollout_steps); the last "
                f"{size % batch} would take no step in any epoch"
            )


def _gaussian_log_prob(actions: Tensor, mean: Tensor, log_std: Tensor) -> Tensor:
    """Σⱼ log N(aⱼ; μⱼ, σⱼ²) over the last axis."""
    z = (actions - mean) / log_std.exp()
    return (-0.5 * z * z - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def _gaussian_entropy(log_std: Tensor) -> Tensor:
    return (log_std + 0.5 * (1 + math.log(2 * math.pi))).sum(-1)


def collect(
    env: TrackingEnv,
    policies: Sequence[FeedbackPolicy],
    buffer: RolloutBuffer,
    generators: Sequence[torch.Generator],
    stack: LearnerStack | None = None,
) -> Rollout:
    """Fill ``buffer`` with T steps of ``env``'s S·N environments, sampling δu ~ π_s(· | obs)
    in seed s's environments [sN, (s+1)N) with noise from ``generators[s]``.

    ``stack``, when it holds exactly ``policies``, computes their means in one batched pass.
    """
    S = len(policies)
    if S != len(generators):
        raise ValueError(f"{S} policies need {S} generators, got {len(generators)}")
    if env.num_envs % S:
        raise ValueError(f"{env.num_envs} environments do not split into {S} seeds")
    N, m = env.num_envs // S, buffer.actions.shape[-1]
    if stack is not None and (
        stack.size != S or any(p is not q for p, (q, _) in zip(policies, stack.pairs, strict=True))
    ):
        raise ValueError("the learner stack does not hold these policies")
    obs = env.observation()
    T = buffer.capacity
    with torch.no_grad():
        if stack is not None:
            log_std = stack.log_std()
            mean_of = stack.frozen_mean()
        else:
            log_std = torch.stack([p.std() for p in policies]).log()
        log_std = log_std.repeat_interleave(N, dim=0)
        std = log_std.exp()
        # The rollout's noise, one draw per seed: (T, S·N, m).
        noise = torch.cat([torch.randn((T, N, m), generator=g) for g in generators], dim=1)
        for t in range(T):
            if stack is not None:
                mean = mean_of(Observation(*(f.view(S, N, -1) for f in obs))).reshape(S * N, m)
            else:
                mean = torch.cat(
                    [p.mean(*(f[s * N : (s + 1) * N] for f in obs)) for s, p in enumerate(policies)]
                )
            action = mean + std * noise[t]
            log_prob = _gaussian_log_prob(action, mean, log_std)
            out = env.step(action)
            buffer.store(
                t, obs, out.final_obs, action, log_prob, out.reward, out.terminated, out.truncated
            )
            obs = out.obs
    return buffer.rollout()


def split(rollout: Rollout, seeds: int) -> list[Rollout]:
    """The rollouts (T, N, …) of each of ``seeds`` consecutive blocks of environments."""
    N = rollout.rewards.shape[1] // seeds

    def part(t: Tensor, s: int) -> Tensor:
        return t[:, s * N : (s + 1) * N]

    def block(s: int) -> Rollout:
        obs, final = (
            Observation(*(part(f, s) for f in o)) for o in (rollout.obs, rollout.final_obs)
        )
        rest = (part(t, s) for t in rollout[2:])
        return Rollout(obs, final, *rest)

    return [block(s) for s in range(seeds)]


def flatten(obs: Observation) -> Observation:
    """(T, N, ·) fields → (T·N, ·)."""
    return Observation(*(f.reshape(-1, f.shape[-1]) for f in obs))


class PPOLosses(NamedTuple):
    """Per seed: (S,) each."""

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
    mean: Tensor,
    log_std: Tensor,
    values: Tensor,
    actions: Tensor,
    old_log_probs: Tensor,
    advantages: Tensor,
    returns: Tensor,
    clip: float,
) -> PPOLosses:
    """The PPO losses of S seeds' minibatches of B samples.

    mean, actions: (S, B, m); log_std: (S, m); values, old_log_probs, advantages, returns:
    (S, B).
    """
    log_probs = _gaussian_log_prob(actions, mean, log_std.unsqueeze(1))
    log_ratio = log_probs - old_log_probs
    ratio = log_ratio.exp()
    surrogate = torch.minimum(ratio * advantages, ratio.clamp(1 - clip, 1 + clip) * advantages)
    value = 0.5 * (values - returns).pow(2).mean(1)
    with torch.no_grad():
        approx_kl = ((ratio - 1) - log_ratio).mean(1)
        clip_fraction = ((ratio - 1).abs() > clip).float().mean(1)
    return PPOLosses(
        -surrogate.mean(1), value, _gaussian_entropy(log_std), approx_kl, clip_fraction
    )


class PPO:
    """One seed's actor, critic and Adam state, updated from rollouts of the batched simulator.

    The parameters and optimiser state live in a row of a :class:`LearnerStack`: its own stack
    of one until :func:`ppo_update` is given several learners, which then share one.
    """

    def __init__(self, policy: GaussianPolicy, critic: Critic, config: PPOConfig) -> None:
        self.policy, self.critic, self.config = policy, critic, config
        self.stack = LearnerStack([(policy, critic)], (config.lr_actor, config.lr_critic))
        self.row = 0

    def update(self, rollout: Rollout, generator: torch.Generator) -> dict[str, float]:
        """K epochs of minibatch steps on ``rollout``; stops early past the target KL."""
        return ppo_update([self], [rollout], [generator])[0]

    def state_dict(self) -> dict[str, object]:
        return {
            "policy": {k: v.detach().clone() for k, v in self.policy.state_dict().items()},
            "critic": {k: v.detach().clone() for k, v in self.critic.state_dict().items()},
            "actor_optimiser": self.stack.optimiser_state(self.row, 0),
            "critic_optimiser": self.stack.optimiser_state(self.row, 1),
        }

    def load_state_dict(self, state: dict[str, object]) -> None:
        # Each entry is the state dict that :meth:`state_dict` wrote for it (or, for the
        # optimisers, torch.optim.Adam's, which older checkpoints hold).
        self.policy.load_state_dict(cast(dict[str, Any], state["policy"]))
        self.critic.load_state_dict(cast(dict[str, Any], state["critic"]))
        self.stack.load_optimiser(self.row, 0, cast(dict[str, Any], state["actor_optimiser"]))
        self.stack.load_optimiser(self.row, 1, cast(dict[str, Any], state["critic_optimiser"]))


def stack_of(learners: Sequence[PPO]) -> LearnerStack:
    """The stack whose rows are ``learners`` in order, built (moving their state) if needed."""
    first = learners[0].stack
    if first.size == len(learners) and all(
        p.stack is first and p.row == i for i, p in enumerate(learners)
    ):
        return first
    config = learners[0].config
    if any(p.config != config for p in learners):
        raise ValueError("learners trained together need one PPO config")
    stack = LearnerStack.from_stacks([(p.stack, p.row) for p in learners])
    for i, p in enumerate(learners):
        p.stack, p.row = stack, i
    return stack


def _stacked(fields: Sequence[Tensor]) -> Tensor:
    """S tensors (T, N, ·) or (T, N) → (S, T·N, ·) or (S, T·N)."""
    return torch.stack([f.reshape(f.shape[0] * f.shape[1], *f.shape[2:]) for f in fields])


Regulariser = Callable[[LearnerStack], Tensor]
"""A term added to every seed's objective at each minibatch step: the stack → (S,) losses."""


def ppo_update(
    learners: Sequence[PPO],
    rollouts: Sequence[Rollout],
    generators: Sequence[torch.Generator],
    regulariser: Regulariser | None = None,
) -> list[dict[str, float]]:
    """K epochs of minibatch steps of each learner on its rollout, all S in one batched pass.

    Each seed draws its minibatch order from its own generator and stops at its own KL target
    (a stopped seed takes no further step and draws nothing more); its statistics are those a
    run of that seed alone reports. ``regulariser``, if given, is added to each seed's
    objective at every step and reported as ``regulariser``.
    """
    stack = stack_of(learners)
    c = learners[0].config
    S = len(learners)
    T, N = rollouts[0].rewards.shape
    L = T * N
    obs = Observation(*(_stacked([r.obs[i] for r in rollouts]) for i in range(4)))
    final = Observation(*(_stacked([r.final_obs[i] for r in rollouts]) for i in range(4)))
    actions = _stacked([r.actions for r in rollouts])
    old_log_probs = _stacked([r.log_probs for r in rollouts])
    with torch.no_grad():
        # The encoder is fixed: the features of the rollout serve every epoch.
        both = stack.features(Observation(*(torch.cat(p, 1) for p in zip(obs, final, strict=True))))
        features = both[:, :L]
        values_both = stack.value(both)

    def to_tn(t: Tensor) -> Tensor:  # (S, T·N) → (T, S·N), the layout of gae()
        return t.reshape(S, T, N).permute(1, 0, 2).reshape(T, S * N)

    def from_tn(t: Tensor) -> Tensor:
        return t.reshape(T, S, N).permute(1, 0, 2).reshape(S, L)

    terminated = torch.cat([r.terminated for r in rollouts], 1)
    done = torch.cat([r.done for r in rollouts], 1)
    rewards = torch.cat([r.rewards for r in rollouts], 1)
    adv_tn, ret_tn = gae(
        rewards,
        to_tn(values_both[:, :L]),
        to_tn(values_both[:, L:]),
        terminated,
        done,
        c.gamma,
        c.gae_lambda,
    )
    advantages, returns = from_tn(adv_tn), from_tn(ret_tn)
    batch = min(c.minibatch_size, L)
    rows = torch.arange(S).unsqueeze(1)
    identity = torch.arange(L)
    active, stopped = [True] * S, [False] * S
    steps = torch.zeros(S)
    totals = torch.zeros(len(PPOLosses._fields), S)
    extra = torch.zeros(S)
    for _ in range(c.epochs):
        if not any(active):
            break
        order = torch.stack(
            [
                torch.randperm(L, generator=g) if a else identity
                for g, a in zip(generators, active, strict=True)
            ]
        )
        for start in range(0, L - batch + 1, batch):
            idx = order[:, start : start + batch]
            f = features[rows, idx]
            adv = advantages[rows, idx]
            adv = (adv - adv.mean(1, keepdim=True)) / (adv.std(1, keepdim=True) + 1e-8)
            losses = ppo_losses(
                stack.mean(f),
                stack.log_std(),
                stack.value(f),
                actions[rows, idx],
                old_log_probs[rows, idx],
                adv,
                returns[rows, idx],
                c.clip,
            )
            for s, over in enumerate((losses.approx_kl > c.target_kl).tolist()):
                if active[s] and over:
                    active[s], stopped[s] = False, True
            if not any(active):
                break
            mask = torch.tensor(active, dtype=torch.float32)
            objective = losses.policy - c.entropy_coef * losses.entropy + losses.value
            if regulariser is not None:
                penalty = regulariser(stack)
                objective = objective + penalty
                extra += mask * penalty.detach()
            grads = stack.gradients((mask * objective).sum())
            stack.clip_(grads, c.max_grad_norm)
            stack.adam_step_(grads, None if all(active) else mask.bool())
            steps += mask
            totals += mask * torch.stack([v.detach() for v in losses])
    means = totals / steps.clamp(min=1)
    with torch.no_grad():
        values = stack.value(features)
    var = returns.var(1)
    explained = 1 - (returns - values).var(1) / var
    stats = []
    names = ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction")
    for s in range(S):
        row = {name: float(means[i, s]) for i, name in enumerate(names)}
        row.update(minibatch_steps=float(steps[s]), kl_stopped=float(stopped[s]))
        if regulariser is not None:
            row["regulariser"] = float(extra[s] / steps[s].clamp(min=1))
        row["explained_variance"] = float(explained[s]) if var[s] > 0 else float("nan")
        stats.append(row)
    return stats
