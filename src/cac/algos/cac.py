"""CAC (Algorithm 1): PPO + the metric reward of Eq. (10) + a CMG phase (freeze-and-learn).

Every ``cac.ppo_updates_per_cmg`` updates, the CMG takes gradient steps on Eq. (9) over states
of the latest rollout with the policy frozen; then the rollout is relabelled with the updated,
now frozen, metric and PPO updates the policy with the CMG frozen.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, cast

import torch
from torch import Tensor

from cac.algos.base import Generators
from cac.algos.config import TrainConfig
from cac.algos.ppo import PPOAlgorithm
from cac.certificates.ccm import (
    ClosedLoop,
    FeedbackTerms,
    applied_control,
    closed_loop,
    feedback_C_M,
    feedback_jacobian,
    feedback_terms,
)
from cac.certificates.fit import reshuffled_batches
from cac.certificates.losses import CMG_GRAD_CLIP, ccm_loss
from cac.certificates.metric import (
    MetricGenerator,
    constant_metric,
    metric_inverse,
    save_metric,
)
from cac.certificates.statistics import condition_stats
from cac.eval.banks import EvalBank
from cac.eval.harness import Evaluation, visited_states
from cac.rl.ppo import Regulariser, flatten
from cac.rl.stack import LearnerStack
from cac.rl.storage import Rollout
from cac.rundir import RunPaths
from cac.sim.rewards import (
    MetricReward,
    RewardFn,
    RewardForm,
    normalise_trace,
)
from cac.sim.tracking import Observation
from cac.systems.base import ControlAffineSystem

CERTIFIED_STATES = 512
"""Visited validation states a checkpoint's certificate is checked on."""


def actor_certificate_penalty(
    obs: Observation,
    features: Tensor,
    d_features: Tensor,
    terms: FeedbackTerms,
    scale: Tensor,
    weight: float,
    margin: float,
    plant: ControlAffineSystem | None = None,
) -> Regulariser:
    """The actor's certificate penalty (``cac.actor_certificate``) at fixed states of S seeds.

    obs: fields (S, P, ·); features: the policy's fixed encoder there, (S, P, d), and
    d_features: their Jacobian ∂features/∂x, (S, P, d, n), both fixed for the update; terms:
    C_M's parts (S, P, ...) under each seed's frozen metric and model; scale: (S,) m̄ =
    mean tr M / n. The penalty of a stack of S policies is, per seed, weight · mean over P of
    relu(λ_max(C_M(u, K)) / m̄ + margin), with u = u* + μ(x) and K = ∂μ/∂x of the current
    parameters, so its gradient reaches the actor through both. With ``plant``, u and K are
    those the plant applies (:func:`~cac.certificates.ccm.applied_control` under its U), and a
    saturated input passes no gradient.
    """

    def penalty(stack: LearnerStack) -> Tensor:
        mu, gain = stack.mean_and_gain(features, d_features)
        u = obs.u_ref + mu
        if plant is not None:
            u, gain = applied_control(plant, u, gain)
        C_M = feedback_C_M(terms, u, gain)
        top = torch.linalg.eigvalsh(C_M)[..., -1] / scale.unsqueeze(1)
        return weight * torch.relu(top + margin).mean(1)

    return penalty


class CACAlgorithm(PPOAlgorithm):
    """PPO whose reward is shaped by a contraction metric that is learned alongside."""

    fits_dynamics = True
    config_sections = ("ppo", "cac")
    config_unread = ("cac.metric_weights",)

    def __init__(
        self, config: TrainConfig, system: ControlAffineSystem, generators: Generators
    ) -> None:
        super().__init__(config, system, generators)
        self.cmg = MetricGenerator.for_system(system, structured=config.cac.structured_metric)
        self.cmg_optimiser = torch.optim.Adam(self.cmg.parameters(), lr=config.cac.cmg_lr)
        self.cmg_steps = 0
        """CMG gradient steps so far."""
        self.cmg_samples = 0
        """States those steps saw, counted with repetition."""
        self.cmg_warmup_taken = 0
        """Steps the warm-up took (at most ``cac.cmg_warmup_steps``)."""
        self.reward_noise: Tensor | None = None
        """ξ of the metric field the reward uses this phase (``metric_sample = "phase"``)."""

    def reward_metric(self, x: Tensor) -> Tensor:
        """The M of the reward at x: (N, n) → (N, n, n): the CMG's mean or this phase's sampled
        field, normalised to trace n·s where so configured, blended with s·I by
        ``cac.reward_metric_blend``; no gradient."""
        c = self.config.cac
        with torch.no_grad():
            if self.reward_noise is None:
                M = self.cmg.M(x)
            else:
                M = metric_inverse(self.cmg.field_with(self.reward_noise)(x))
            if c.reward_metric == "normalised":
                M = normalise_trace(M, self.system.n * c.metric_scale)
            if c.reward_metric_blend > 0:
                eye = torch.eye(self.system.n, dtype=M.dtype, device=M.device)
                M = (1 - c.reward_metric_blend) * M + c.reward_metric_blend * c.metric_scale * eye
        return M

    def reward(self) -> RewardFn:
        return MetricReward(self.reward_metric, cast(RewardForm, self.config.cac.reward_form))

    def prepare(self, rollout: Rollout, iteration: int) -> tuple[Rollout, dict[str, float]]:
        c = self.config.cac
        if iteration % c.ppo_updates_per_cmg != 0:
            return rollout, {}
        parts: dict[str, float] = {}
        if iteration == 0 and c.cmg_warmup_steps > 0:
            parts = self._cmg_phase(rollout, c.cmg_warmup_steps, c.cmg_warmup_target)
            self.cmg_warmup_taken = self.cmg_steps
        parts.update(self._cmg_phase(rollout, c.cmg_steps))
        parts.update(self.summary())
        if c.metric_sample == "phase":
            self.reward_noise, _ = self.cmg.field_sample(self.generators["cmg"])
        # The rewards under the just updated, now frozen, metric.
        return self.label(rollout), parts

    def _loop(self, loop: ClosedLoop) -> ClosedLoop:
        """``loop`` cut from the graph, as the CMG's certificate takes it
        (``cac.certificate_loop``)."""
        loop = loop.detached()
        return loop.applied(self.system) if self.config.cac.certificate_loop == "applied" else loop

    def _cmg_phase(
        self, rollout: Rollout, steps: int, target: float | None = None
    ) -> dict[str, float]:
        """Up to ``steps`` CMG gradient steps on states of ``rollout`` under the frozen policy;
        with ``target``, stop once the CCM terms average at or below it."""
        c, generator, learned = self.config.cac, self.generators["cmg"], self.model()
        obs = flatten(rollout.obs)
        size = obs.x.shape[0]
        batch = min(c.cmg_batch, size)
        frozen = None
        if c.cmg_sampling == "shuffle":
            # The policy and the model are frozen for the phase: one closed loop serves all steps.
            frozen = self._loop(closed_loop(learned, *obs[:3], self.policy.mean, obs.t))
        batches = reshuffled_batches(size, batch, generator)
        parts: dict[str, float] = {}
        for _ in range(steps):
            if frozen is None:
                idx = torch.randint(size, (batch,), generator=generator)
            else:
                idx = next(batches)
            x, x_ref, u_ref, t = (f[idx] for f in obs)
            if frozen is None:
                loop = self._loop(closed_loop(learned, x, x_ref, u_ref, self.policy.mean, t))
            else:
                loop = ClosedLoop(*(term[idx] for term in frozen))
            error = self.system.state_error(x, x_ref)
            # α(r) of the entropy term: r at (x, x*) under the CMG as it stands at this step,
            # not the reward the rollout was labelled with (the previous phase's metric, at the
            # next state); it only weighs the entropy.
            M_reward = self.reward_metric(x)
            loss = ccm_loss(
                self.cmg.sampler(x, generator),
                loop,
                x,
                error,
                c.ccm,
                entropy=self.cmg.entropy(x) if c.cmg_entropy else None,
                M_reward=M_reward,
                generator=generator,
                driftless=self.system.spec.driftless,
                reward_form=cast(RewardForm, c.reward_form),
            )
            if not torch.isfinite(loss.total):
                raise RuntimeError("the CMG loss became non-finite; lower cac.cmg_lr")
            self.cmg_optimiser.zero_grad(set_to_none=True)
            loss.total.backward()
            torch.nn.utils.clip_grad_norm_(self.cmg.parameters(), CMG_GRAD_CLIP)
            self.cmg_optimiser.step()
            self.cmg_steps += 1
            self.cmg_samples += x.shape[0]
            parts = {f"cmg_{k}": float(v.detach()) for k, v in loss.parts.items()}
            parts["cmg_loss"] = float(loss.total.detach())
            conditions = sum(v for k, v in parts.items() if k not in ("cmg_entropy", "cmg_loss"))
            if target is not None and conditions <= target:
                break
        return parts

    @classmethod
    def regulariser(
        cls, algorithms: Sequence[PPOAlgorithm], rollouts: Sequence[Rollout]
    ) -> Regulariser | None:
        learners = [cast(CACAlgorithm, a) for a in algorithms]
        c = learners[0].config.cac
        if c.actor_certificate <= 0:
            return None
        parts = [a.certificate_states(r) for a, r in zip(learners, rollouts, strict=True)]
        obs = Observation(*(torch.stack(f) for f in zip(*(p[0] for p in parts), strict=True)))
        d_features = torch.stack([p[1] for p in parts])
        terms = FeedbackTerms(*(torch.stack(f) for f in zip(*(p[2] for p in parts), strict=True)))
        scale = torch.stack([p[3] for p in parts])
        # The encoder has no parameters: its features at these states serve every step.
        features = learners[0].policy.encoder(*obs)
        plant = learners[0].system if c.certificate_loop == "applied" else None
        return actor_certificate_penalty(
            obs, features, d_features, terms, scale, c.actor_certificate, c.ccm.margin, plant
        )

    def certificate_states(
        self, rollout: Rollout
    ) -> tuple[Observation, Tensor, FeedbackTerms, Tensor]:
        """``cac.actor_certificate_states`` states of ``rollout`` (drawn from the CMG's stream),
        the Jacobian ∂features/∂x of the policy's fixed encoder there, the parts of C_M under
        the frozen model and the penalty's metric (the CMG's, or I), and m̄ = mean tr M / n."""
        c = self.config.cac
        obs = flatten(rollout.obs)
        idx = torch.randperm(obs.x.shape[0], generator=self.generators["cmg"])
        obs = Observation(*(f[idx[: c.actor_certificate_states]] for f in obs))
        n = self.system.n
        W_fn = self.cmg.W if c.actor_certificate_metric == "cmg" else constant_metric(n)
        with torch.no_grad():
            loop = closed_loop(self.model(), obs.x, obs.x_ref, obs.u_ref)
            terms = feedback_terms(W_fn, loop, obs.x, c.ccm.lam)
            M = metric_inverse(W_fn(obs.x))
        scale = M.diagonal(dim1=-2, dim2=-1).sum(-1).mean() / n
        d_features = feedback_jacobian(self.policy.encoder, *obs).detach()
        return obs, d_features, terms, scale

    def validation_figures(self, evaluation: Evaluation, bank: EvalBank) -> dict[str, float]:
        c = self.config.cac
        if c.checkpoint_certificate <= 0:
            return {}
        generator = torch.Generator().manual_seed(self.config.seed)
        states = visited_states(bank, evaluation.rollout, CERTIFIED_STATES, generator)
        stats = condition_stats(self.model(), self.cmg, states, self.policy.mean, c.ccm.lam)
        key = "C_M_applied" if c.certificate_loop == "applied" else "C_M"
        return {"validation_C_M_fraction": stats[f"{key}_negative_fraction"]}

    def certified(self, figures: dict[str, float]) -> bool:
        required = self.config.cac.checkpoint_certificate
        return required <= 0 or figures["validation_C_M_fraction"] >= required

    def summary(self) -> dict[str, Any]:
        return {
            "cmg_steps": self.cmg_steps,
            "cmg_samples": self.cmg_samples,
            "cmg_warmup_steps_taken": self.cmg_warmup_taken,
        }

    def state_dict(self) -> dict[str, Any]:
        return {
            **super().state_dict(),
            "cmg": self.cmg.state_dict(),
            "cmg_optimiser": self.cmg_optimiser.state_dict(),
            "cmg_counts": self.summary(),
            "reward_noise": self.reward_noise,
        }

    def load_state_dict(self, payload: dict[str, Any]) -> None:
        super().load_state_dict(payload)
        self.cmg.load_state_dict(payload["cmg"])
        self.cmg_optimiser.load_state_dict(payload["cmg_optimiser"])
        counts = payload["cmg_counts"]
        self.cmg_steps, self.cmg_samples = int(counts["cmg_steps"]), int(counts["cmg_samples"])
        self.cmg_warmup_taken = int(counts["cmg_warmup_steps_taken"])
        self.reward_noise = payload["reward_noise"]

    def save_best(self, run: RunPaths, extra: dict[str, Any]) -> None:
        super().save_best(run, extra)
        save_metric(run.metric, self.cmg, self.config.cac.ccm.lam, extra)
