"""What an algorithm says to the shared training loop (:mod:`cac.algos.loop`).

Two kinds exist:

- :class:`RolloutAlgorithm` (PPO, CAC, C3M): trained on rollouts of its own policy. The loop
  collects, validates, checkpoints and resumes; the algorithm says what it adds to a rollout
  (:meth:`~RolloutAlgorithm.reward` and :meth:`~RolloutAlgorithm.prepare`), what it updates
  (:meth:`~RolloutAlgorithm.update`), what it checkpoints (:meth:`~RolloutAlgorithm.state_dict`,
  :meth:`~RolloutAlgorithm.save_best`) and what controller it yields
  (:meth:`~Algorithm.load_controller`).
- :class:`FittedAlgorithm` (LQR, SD-LQR): nothing trained on rollouts; models are fitted once.

Both see the learned dynamics model when ``fits_dynamics`` is set; its simulated data is part
of the run's budget. A method that reads ``cac.true_model`` may be given the true system instead
(an ablation of the model's error).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, ClassVar

import torch

from cac.algos.config import TrainConfig, config_diff, from_dict, to_dict
from cac.algos.fit_dynamics import FitResult
from cac.eval.banks import EvalBank
from cac.eval.controllers import Controller
from cac.eval.harness import Evaluation
from cac.models.dynamics import LearnedSystem
from cac.models.policy import FeedbackPolicy, PolicyController
from cac.rl.stack import LearnerStack
from cac.rl.storage import Rollout
from cac.rundir import RunPaths
from cac.sim.rewards import RewardFn, tracking_reward
from cac.sim.tracking import Observation
from cac.systems import system_name
from cac.systems.base import ControlAffineSystem

Generators = dict[str, torch.Generator]
"""The run's saved random streams by name: ``actions`` (collection), ``ppo``, ``cmg``."""


def check_trained_for(path: Path, system: str, config: TrainConfig) -> None:
    """Refuse a saved network or model of another system than the run's config names.

    Names are compared as registry names: a learned model knows its system by ``SPEC.name``
    (``myrobot``), the config by the name it was given (``myrobot:MyRobot``).
    """
    if system_name(system) != system_name(config.system):
        raise ValueError(
            f"{path} was trained for {system!r}, but the run's config.json names "
            f"{config.system!r}: the config was edited, or the file comes from another run"
        )


def _under(key: str, sections: tuple[str, ...]) -> bool:
    """Whether the dotted ``key`` is one of ``sections`` or lies inside one of them."""
    return any(key == s or key.startswith(s + ".") for s in sections)


class Algorithm(ABC):
    """A training method; one instance per run, built by the loop with the run's system."""

    fits_dynamics: ClassVar[bool] = False
    """Fit the learned model f̂, B̂ first (its simulated steps count toward the budget)."""
    config_sections: ClassVar[tuple[str, ...] | None] = None
    """The dotted sections of :class:`~cac.algos.config.TrainConfig` the method reads (e.g.
    ``("ppo", "cac.dynamics")``), besides the top-level scalars; None for all of them. A run
    is another run's config only where these differ, so a change to CAC's defaults leaves
    PPO's runs resumable and current."""
    config_unread: ClassVar[tuple[str, ...]] = ()
    """Dotted fields inside :attr:`config_sections` the method still does not read (CAC's
    ``cac.metric_weights`` belongs to ``cac-fixed-metric``): ``--set`` refuses to change them
    and a run's config is compared without them."""

    def __init__(
        self, config: TrainConfig, system: ControlAffineSystem, generators: Generators
    ) -> None:
        self.config, self.system, self.generators = config, system, generators
        self.learned: ControlAffineSystem | None = None
        """The model the method plans with: the fitted one, or the true system."""

    def attach_model(self, learned: ControlAffineSystem) -> None:
        """Receive the frozen learned model (after the fit, or on resume from ``dynamics/``),
        or the true system where :meth:`uses_true_model`."""
        if isinstance(learned, LearnedSystem):
            for p in learned.model.parameters():
                p.requires_grad_(False)
        self.learned = learned

    def model(self) -> ControlAffineSystem:
        """The model of the dynamics the method plans with (learned, or the true system where
        :meth:`uses_true_model`); an error for an algorithm that has none attached."""
        if self.learned is None:
            raise RuntimeError(f"{type(self).__name__} has no dynamics model attached")
        return self.learned

    @classmethod
    def uses_true_model(cls, config: TrainConfig) -> bool:
        """Whether a run of ``config`` gives the method the true system in place of a learned
        model (``cac.true_model``, for a method that reads it)."""
        return cls.fits_dynamics and cls.reads("cac.true_model") and config.cac.true_model

    @classmethod
    def fits_model(cls, config: TrainConfig) -> bool:
        """Whether a run of ``config`` fits the learned model (and spends its data steps)."""
        return cls.fits_dynamics and not cls.uses_true_model(config)

    @classmethod
    def used_config(cls, data: dict[str, Any]) -> dict[str, Any]:
        """The part of a config dict (:func:`~cac.algos.config.to_dict`) the method reads."""
        if cls.config_sections is None:
            used = dict(data)
        else:
            used = {k: v for k, v in data.items() if not isinstance(v, dict)}
        for section in cls.config_sections or ():
            *parents, last = section.split(".")
            source, target = data, used
            for key in parents:
                source = source.get(key, {})
                target = target.setdefault(key, {})
            if last in source:
                target[last] = source[last]
        for field in cls.config_unread:
            *parents, last = field.split(".")
            target = used
            for key in parents:
                # A copy: the section may be the caller's own dict, taken whole above.
                target[key] = dict(target.get(key, {}))
                target = target[key]
            target.pop(last, None)
        return used

    @classmethod
    def reads(cls, key: str) -> bool:
        """Whether the dotted config ``key`` (``"cac.ccm.lam"``) is one the method reads."""
        if "." not in key:
            return True
        if _under(key, cls.config_unread):
            return False
        return cls.config_sections is None or _under(key, cls.config_sections)

    @classmethod
    def config_changes(cls, saved: dict[str, Any], wanted: TrainConfig) -> list[str]:
        """Where a run's saved ``config.json`` differs from ``wanted`` in what the method reads.

        A field the saved config predates counts at today's default: a new option defaults to
        the behaviour from before it existed, so older runs stay current. A saved config that
        no longer parses is compared as it stands (its differences are then named)."""
        try:
            saved = to_dict(from_dict(TrainConfig, saved))
        except ValueError:
            pass
        return config_diff(cls.used_config(saved), cls.used_config(to_dict(wanted)))

    @classmethod
    @abstractmethod
    def load_controller(cls, run: RunPaths, config: TrainConfig) -> Controller:
        """The controller a finished run directory holds (what ``cac eval`` scores)."""

    @classmethod
    def load_policy(cls, run: RunPaths, config: TrainConfig) -> FeedbackPolicy | None:
        """The policy network of a finished run, for export; None for a controller without one
        (the Riccati controllers solve an equation every step)."""
        return None


class RolloutAlgorithm(Algorithm):
    """An algorithm trained on rollouts of :attr:`policy` (PPO, CAC, C3M)."""

    policy: FeedbackPolicy
    """The feedback law the collector samples and the validation bank scores (its mean)."""

    @classmethod
    def load_controller(cls, run: RunPaths, config: TrainConfig) -> Controller:
        """The saved best policy's mean; an algorithm whose policy is a network only says how
        to load it (:meth:`~Algorithm.load_policy`)."""
        policy = cls.load_policy(run, config)
        if policy is None:
            raise NotImplementedError(f"{cls.__name__} saves no policy network; say how to load it")
        return PolicyController(policy)

    def reward(self) -> RewardFn:
        """The reward of a transition, r(x′, δx′) (PPO's by default); the loop labels every
        fresh rollout with it (:meth:`label`)."""
        return tracking_reward

    def label(self, rollout: Rollout) -> Rollout:
        """``rollout`` with the rewards of :meth:`reward` at the states its steps reached, all
        T·N at once (the simulator's own reward is PPO's; several seeds share a simulator)."""
        final = Observation(*(f.reshape(-1, f.shape[-1]) for f in rollout.final_obs))
        rewards = self.reward()(final.x, self.system.state_error(final.x, final.x_ref))
        return rollout._replace(rewards=rewards.reshape(rollout.rewards.shape))

    @classmethod
    def learner_stack(cls, algorithms: Sequence[RolloutAlgorithm]) -> LearnerStack | None:
        """The stack that computes the policies of ``algorithms`` (seeds of one config) in one
        batched pass while collecting; None to call each policy in turn."""
        return None

    @classmethod
    def update_all(
        cls, algorithms: Sequence[RolloutAlgorithm], rollouts: Sequence[Rollout]
    ) -> list[dict[str, float]]:
        """:meth:`update` of each seed on its rollout; PPO's does all seeds in one pass."""
        return [a.update(r) for a, r in zip(algorithms, rollouts, strict=True)]

    def prepare(self, rollout: Rollout, iteration: int) -> tuple[Rollout, dict[str, float]]:
        """Work on a fresh rollout before the update (CAC: the CMG phase and its relabelling)."""
        return rollout, {}

    def validation_figures(self, evaluation: Evaluation, bank: EvalBank) -> dict[str, float]:
        """What a validation logs in ``metrics.csv`` besides its MAUC (CAC, when a certificate
        is required of the selected checkpoint: the fraction of visited states where it
        holds)."""
        return {}

    def certified(self, figures: dict[str, float]) -> bool:
        """Whether a validated checkpoint meets the algorithm's certificate requirement (none
        by default). The loop keeps a certified checkpoint over any uncertified one, and the
        lower validation MAUC among equals."""
        return True

    def divergence_hint(self) -> str:
        """What to lower when the policy's outputs stop being finite."""
        c = self.config.ppo
        return (
            f"lower ppo.lr_actor (now {c.lr_actor:g}) and ppo.lr_critic (now {c.lr_critic:g}), "
            f"or ppo.max_grad_norm (now {c.max_grad_norm:g})"
        )

    @abstractmethod
    def update(self, rollout: Rollout) -> dict[str, float]:
        """One update on ``rollout``; returns the figures logged in ``metrics.csv``."""

    def summary(self) -> dict[str, Any]:
        """Figures of the whole run for ``summary.json`` (CAC: CMG steps and samples)."""
        return {}

    @abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Everything to resume exactly: networks and optimisers, under top-level keys of the
        run checkpoint (``config``, ``run``, ``env``, ``generators`` are the loop's)."""

    @abstractmethod
    def load_state_dict(self, payload: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` from a checkpoint payload (KeyError if a part is missing)."""

    @abstractmethod
    def save_best(self, run: RunPaths, extra: dict[str, Any]) -> None:
        """Write the networks of the best validation checkpoint (``policy.pt``, …)."""


class FittedAlgorithm(Algorithm):
    """A controller with nothing trained on rollouts, only models fitted to data."""

    @abstractmethod
    def fit(self, run: RunPaths, fit: FitResult | None, log: Callable[[str], None]) -> None:
        """Fit what the controller needs into ``run`` (``fit``: the dynamics fit, if any)."""
