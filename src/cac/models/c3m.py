"""The C3M controller δu = w₂(x, x*)·tanh(w₁(x, x*)·e) (Sun, Jha, Fan, CoRL 2020; SPEC §9).

w₁: (x, x*) → R^{c×n} and w₂: (x, x*) → R^{m×c} are MLPs over the box-normalised states; e is
the tracking error scaled by Xₑ (angles wrapped) and δu is scaled by U's half-width. The same
:class:`~cac.models.policy.FeedbackPolicy` interface (``mean`` / ``std``) as the PPO actor lets
the shared rollout collector drive it (with a fixed exploration std).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import torch
from torch import Tensor, nn

from cac.checkpoints import load_network, save_network
from cac.models.mlp import mlp
from cac.models.policy import ObservationEncoder
from cac.sim.tracking import Observation
from cac.systems import make_system
from cac.systems.base import ControlAffineSystem


@dataclass(frozen=True)
class C3MNetConfig:
    system: str
    hidden: tuple[int, ...] = (128, 128)
    width: int = 32
    """c: rows of w₁ (the width of the tanh layer)."""
    explore_std: float = 0.1
    """Std of the exploration noise on δu while collecting, as a fraction of U's half-width."""

    def __post_init__(self) -> None:
        if self.width < 1 or not self.hidden or min(self.hidden) < 1:
            raise ValueError("c3m.width and c3m.hidden must be positive")
        if not self.explore_std > 0:
            raise ValueError(f"c3m.explore_std must be positive, got {self.explore_std}")


class C3MController(nn.Module):
    """δu = s_U ∘ w₂(x, x*) tanh(w₁(x, x*) ẽ), ẽ = e / half-width(Xₑ)."""

    def __init__(self, config: C3MNetConfig, system: ControlAffineSystem | None = None) -> None:
        super().__init__()
        system = make_system(config.system) if system is None else system
        self.config = config
        self.n, self.m, self.c = system.n, system.m, config.width
        self.encoder = ObservationEncoder(system)
        self.w1 = mlp(2 * system.n, config.hidden, self.c * system.n)
        self.w2 = mlp(2 * system.n, config.hidden, system.m * self.c)

    def mean(self, x: Tensor, x_ref: Tensor, u_ref: Tensor, t: Tensor) -> Tensor:
        """δu: (N, m); u* and t are not inputs of C3M's controller."""
        enc = self.encoder
        states = torch.cat(
            ((x - enc.x_center) / enc.x_scale, (x_ref - enc.x_center) / enc.x_scale), -1
        )
        e = enc.error(x, x_ref)
        w1 = self.w1(states).reshape(-1, self.c, self.n)
        w2 = self.w2(states).reshape(-1, self.m, self.c)
        hidden = torch.tanh(torch.einsum("ncj,nj->nc", w1, e / enc.e_scale))
        return enc.u_scale * torch.einsum("nmc,nc->nm", w2, hidden)

    def std(self) -> Tensor:
        """Exploration std of δu while collecting: (m,)."""
        return self.config.explore_std * self.encoder.u_scale

    def forward(self, obs: Observation) -> Tensor:
        return self.mean(*obs)


def save_c3m(
    path: str | Path, controller: C3MController, extra: dict[str, Any] | None = None
) -> None:
    save_network(path, "cac-c3m", controller.config, controller, extra)


def load_c3m(path: str | Path) -> C3MController:
    # load_network returns what the builder made, here a C3MController.
    return cast(
        C3MController,
        load_network(path, "cac-c3m", "C3M controller", lambda c: C3MController(C3MNetConfig(**c))),
    )
