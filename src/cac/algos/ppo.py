"""PPO (the baseline): the shared PPO core on the reward 1/(1 + ‖δx‖) (SPEC §5, §8)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar, cast

from cac.algos.base import Generators, RolloutAlgorithm, check_trained_for
from cac.algos.config import TrainConfig
from cac.models.policy import (
    Critic,
    GaussianPolicy,
    PolicyConfig,
    load_policy,
    save_policy,
)
from cac.rl.ppo import PPO, Regulariser, ppo_update, stack_of
from cac.rl.stack import LearnerStack
from cac.rl.storage import Rollout
from cac.rundir import RunPaths
from cac.systems.base import ControlAffineSystem


class PPOAlgorithm(RolloutAlgorithm):
    """A Gaussian actor and a critic updated by clipped PPO on every rollout."""

    config_sections: ClassVar[tuple[str, ...] | None] = ("ppo",)

    def __init__(
        self, config: TrainConfig, system: ControlAffineSystem, generators: Generators
    ) -> None:
        super().__init__(config, system, generators)
        c = config.ppo
        self.policy: GaussianPolicy = GaussianPolicy(
            PolicyConfig(config.system, c.actor_hidden, c.init_std, c.bound_mean), system
        )
        self.ppo = PPO(self.policy, Critic(system, c.critic_hidden), c)

    def update(self, rollout: Rollout) -> dict[str, float]:
        return self.update_all([self], [rollout])[0]

    @classmethod
    def learner_stack(cls, algorithms: Sequence[RolloutAlgorithm]) -> LearnerStack:
        return stack_of([cast(PPOAlgorithm, a).ppo for a in algorithms])

    @classmethod
    def update_all(
        cls, algorithms: Sequence[RolloutAlgorithm], rollouts: Sequence[Rollout]
    ) -> list[dict[str, float]]:
        learners = [cast(PPOAlgorithm, a) for a in algorithms]
        return ppo_update(
            [a.ppo for a in learners],
            rollouts,
            [a.generators["ppo"] for a in learners],
            cls.regulariser(learners, rollouts),
        )

    @classmethod
    def regulariser(
        cls, algorithms: Sequence[PPOAlgorithm], rollouts: Sequence[Rollout]
    ) -> Regulariser | None:
        """A term the seeds' actor-critic objective adds at every minibatch step (None: PPO's
        own loss); built once per update from each seed's latest rollout."""
        return None

    def state_dict(self) -> dict[str, Any]:
        return {"ppo": self.ppo.state_dict()}

    def load_state_dict(self, payload: dict[str, Any]) -> None:
        self.ppo.load_state_dict(payload["ppo"])

    def save_best(self, run: RunPaths, extra: dict[str, Any]) -> None:
        save_policy(run.policy, self.policy, extra)

    @classmethod
    def load_policy(cls, run: RunPaths, config: TrainConfig) -> GaussianPolicy:
        policy = load_policy(run.policy)
        check_trained_for(run.policy, policy.config.system, config)
        return policy
