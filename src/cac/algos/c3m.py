"""C3M (SPEC §9): a controller and a deterministic metric trained jointly on Eq. (9).

No reward is optimised: every round of rollouts (exploration noise of fixed std) supplies
states, and ``c3m.grad_steps`` gradient steps of the CCM loss, without the entropy term, train
the controller through u and K and the metric through W.
"""

from __future__ import annotations

from typing import Any

import torch

from cac.algos.base import Generators, RolloutAlgorithm, check_trained_for
from cac.algos.config import TrainConfig
from cac.certificates.ccm import closed_loop
from cac.certificates.losses import CMG_GRAD_CLIP, ccm_loss
from cac.certificates.metric import MetricGenerator, save_metric
from cac.models.c3m import C3MController, C3MNetConfig, load_c3m, save_c3m
from cac.rl.ppo import flatten
from cac.rl.storage import Rollout
from cac.rundir import RunPaths
from cac.systems.base import ControlAffineSystem


class C3MAlgorithm(RolloutAlgorithm):
    """The C3M controller δu = w₂ tanh(w₁ e) and its metric, on the learned model."""

    fits_dynamics = True
    config_sections = ("ppo", "c3m", "cac.dynamics")
    # The C3M controller has its own shape and exploration (c3m.hidden, c3m.explore_std).
    config_unread = ("ppo.actor_hidden", "ppo.init_std", "ppo.bound_mean")

    def __init__(
        self, config: TrainConfig, system: ControlAffineSystem, generators: Generators
    ) -> None:
        super().__init__(config, system, generators)
        c = config.c3m
        net = C3MNetConfig(config.system, c.hidden, c.width, c.explore_std)
        self.policy: C3MController = C3MController(net, system)
        self.cmg = MetricGenerator.for_system(
            system, structured=c.structured_metric, stochastic=False
        )
        parameters = [*self.policy.parameters(), *self.cmg.parameters()]
        self.optimiser = torch.optim.Adam(parameters, lr=c.lr)

    def divergence_hint(self) -> str:
        return f"lower c3m.lr (now {self.config.c3m.lr:g})"

    def update(self, rollout: Rollout) -> dict[str, float]:
        """Gradient steps on Eq. (9) (no entropy) for the controller and metric jointly."""
        c, generator, learned = self.config.c3m, self.generators["cmg"], self.model()
        obs = flatten(rollout.obs)
        parts: dict[str, float] = {}
        for _ in range(c.grad_steps):
            size = obs.x.shape[0]
            idx = torch.randint(size, (min(c.batch, size),), generator=generator)
            x, x_ref, u_ref, t = (f[idx] for f in obs)
            # u and K keep their graph: the controller learns through C_M.
            loop = closed_loop(learned, x, x_ref, u_ref, self.policy.mean, t)
            loss = ccm_loss(
                self.cmg.W,
                loop,
                x,
                self.system.state_error(x, x_ref),
                c.ccm,
                generator=generator,
                driftless=self.system.spec.driftless,
            )
            if not torch.isfinite(loss.total):
                raise RuntimeError("the C3M loss became non-finite; lower c3m.lr")
            self.optimiser.zero_grad(set_to_none=True)
            loss.total.backward()
            params = [*self.policy.parameters(), *self.cmg.parameters()]
            torch.nn.utils.clip_grad_norm_(params, CMG_GRAD_CLIP)
            self.optimiser.step()
            parts = {f"c3m_{k}": float(v.detach()) for k, v in loss.parts.items()}
            parts["c3m_loss"] = float(loss.total.detach())
        return parts

    def state_dict(self) -> dict[str, Any]:
        return {
            "controller": self.policy.state_dict(),
            "c3m_optimiser": self.optimiser.state_dict(),
            "cmg": self.cmg.state_dict(),
        }

    def load_state_dict(self, payload: dict[str, Any]) -> None:
        self.policy.load_state_dict(payload["controller"])
        self.optimiser.load_state_dict(payload["c3m_optimiser"])
        self.cmg.load_state_dict(payload["cmg"])

    def save_best(self, run: RunPaths, extra: dict[str, Any]) -> None:
        save_c3m(run.policy, self.policy, extra)
        save_metric(run.metric, self.cmg, self.config.c3m.ccm.lam, extra)

    @classmethod
    def load_policy(cls, run: RunPaths, config: TrainConfig) -> C3MController:
        controller = load_c3m(run.policy)
        check_trained_for(run.policy, controller.config.system, config)
        return controller
