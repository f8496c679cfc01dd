"""The learned control-affine model ẋ ≈ f̂(x) + B̂(x)u (paper §3.1, Eq. 8; SPEC §6).

:class:`LearnedSystem` wraps the networks behind the same interface as a true system
(``f``, ``B``, ``B_perp``, ``n``, ``m``, bounds), so that downstream code cannot tell them apart.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from cac.models.mlp import mlp
from cac.systems.base import ControlAffineSystem, SystemSpec


class DynamicsModel(nn.Module):
    """f̂_ξ: n → (256, 256) Tanh → n and B̂_ζ: n → (256, 256) Tanh → n·m.

    Inputs are scaled to [−1, 1] by the state box X and outputs by per-coordinate scales of ẋ
    and U fitted to the data, so that both networks work on numbers of order one.
    """

    x_center: Tensor
    x_scale: Tensor
    xdot_scale: Tensor
    u_scale: Tensor

    def __init__(self, n: int, m: int, hidden: Sequence[int] = (256, 256)) -> None:
        super().__init__()
        self.n, self.m = n, m
        self.f_net = mlp(n, hidden, n)
        self.B_net = mlp(n, hidden, n * m)
        for name in ("x_center", "x_scale", "xdot_scale"):
            self.register_buffer(name, torch.ones(n) if "scale" in name else torch.zeros(n))
        self.register_buffer("u_scale", torch.ones(m))

    def set_scales(self, x_min: Tensor, x_max: Tensor, xdot_scale: Tensor, u_scale: Tensor) -> None:
        """Fix the input and output scales (before training)."""
        self.x_center.copy_((x_max + x_min) / 2)
        self.x_scale.copy_((x_max - x_min) / 2)
        self.xdot_scale.copy_(xdot_scale.clamp_min(1e-3))
        self.u_scale.copy_(u_scale.clamp_min(1e-3))

    def _input(self, x: Tensor) -> Tensor:
        return (x - self.x_center) / self.x_scale

    def f(self, x: Tensor) -> Tensor:
        """f̂(x): (N, n) → (N, n)."""
        return self.xdot_scale * self.f_net(self._input(x))

    def B(self, x: Tensor) -> Tensor:
        """B̂(x): (N, n) → (N, n, m)."""
        raw = self.B_net(self._input(x)).reshape(x.shape[0], self.n, self.m)
        return raw * self.xdot_scale[:, None] / self.u_scale[None, :]

    def forward(self, x: Tensor, u: Tensor) -> Tensor:
        """ẋ̂ = f̂(x) + B̂(x)u. x: (N, n), u: (N, m) → (N, n)."""
        return self.f(x) + torch.einsum("nij,nj->ni", self.B(x), u)


@dataclass(frozen=True)
class NoParams:
    """A learned model has no physical constants to scale."""


class LearnedSystem(ControlAffineSystem):
    """A learned model behind the interface of a true system: the task constants of ``spec``
    (boxes, dt, references) and the dynamics of ``model``."""

    Params = NoParams

    def __init__(self, spec: SystemSpec, model: DynamicsModel) -> None:
        if (model.n, model.m) != (spec.n, spec.m):
            raise ValueError(
                f"model dimensions ({model.n}, {model.m}) do not match {spec.name} "
                f"({spec.n}, {spec.m})"
            )
        super().__init__(spec=spec)
        self.model = model

    def __repr__(self) -> str:
        return f"LearnedSystem({self.spec.name})"

    def f(self, x: Tensor) -> Tensor:
        return self.model.f(x)

    def B(self, x: Tensor) -> Tensor:
        return self.model.B(x)

    def with_params(self, **overrides: float) -> ControlAffineSystem:
        raise ValueError(f"a learned {self.name} model has no physical constants to replace")
