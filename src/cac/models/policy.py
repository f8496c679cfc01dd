"""Actor and critic networks over the named observation fields (SPEC §5, §8).

Both read (x, x*, u*, t) through an :class:`ObservationEncoder` whose fixed normalisation (the
system's boxes) is part of the saved network. The actor is a Gaussian over δu with a
state-independent log-std (paper Table 2); its mean is the deterministic controller used in
evaluation and in the CCM conditions (K = ∂δu/∂x).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, cast

import torch
from torch import Tensor, nn

from cac.checkpoints import load_network, save_network
from cac.models.mlp import mlp
from cac.sim.tracking import Observation
from cac.systems import make_system
from cac.systems.base import ControlAffineSystem, wrapped_difference


class ObservationEncoder(nn.Module):
    """(x, x*, u*, t) → features [x̃, x̃*, ẽ, ũ*, t] of size 3n + m + 1.

    x̃ and x̃* are scaled by the box X, the tracking error e = x − x* (angles wrapped) by Xₑ, and
    u* by U, so that every feature is of order one.
    """

    # Registered buffers, declared so that they type as tensors rather than modules.
    x_center: Tensor
    x_scale: Tensor
    e_scale: Tensor
    u_center: Tensor
    u_scale: Tensor
    wrapped: Tensor

    def __init__(self, system: ControlAffineSystem) -> None:
        super().__init__()
        half_xe = ((system.xe_max - system.xe_min) / 2).float()
        self.register_buffer("x_center", ((system.x_max + system.x_min) / 2).float())
        self.register_buffer("x_scale", ((system.x_max - system.x_min) / 2).float())
        self.register_buffer("e_scale", torch.where(half_xe > 0, half_xe, self.x_scale))
        self.register_buffer("u_center", ((system.u_max + system.u_min) / 2).float())
        self.register_buffer("u_scale", ((system.u_max - system.u_min) / 2).float())
        self.register_buffer("wrapped", system.wrapped_mask.clone())
        # A Python flag, fixed at construction, keeps the graph static (tracing, export).
        self.has_wrapped = bool(system.wrapped_mask.any())
        self.features = 3 * system.n + system.m + 1
        self.u_ref_columns = slice(3 * system.n, 3 * system.n + system.m)
        """Where ũ* sits in the features (read by a bounded mean)."""

    def error(self, x: Tensor, x_ref: Tensor) -> Tensor:
        """e = x − x* with wrapped angles in (−π, π]."""
        return wrapped_difference(x, x_ref, self.wrapped) if self.has_wrapped else x - x_ref

    def forward(self, x: Tensor, x_ref: Tensor, u_ref: Tensor, t: Tensor) -> Tensor:
        e = self.error(x, x_ref)
        return torch.cat(
            (
                (x - self.x_center) / self.x_scale,
                (x_ref - self.x_center) / self.x_scale,
                e / self.e_scale,
                (u_ref - self.u_center) / self.u_scale,
                t,
            ),
            dim=-1,
        )


@dataclass(frozen=True)
class PolicyConfig:
    """Shape of an actor, saved with its weights."""

    system: str
    hidden: tuple[int, ...] = (64, 64)
    init_std: float = 0.3
    """Initial std of δu as a fraction of U's half-width."""
    bound_mean: bool = False
    """Squash the mean command u* + μ into U (see :meth:`GaussianPolicy.output`), so that the
    deterministic controller stays inside U (up to rounding) and its gain K decays smoothly
    towards a bound instead of dropping to zero past it."""

    def __post_init__(self) -> None:
        if not self.init_std > 0:
            raise ValueError(f"init_std must be positive, got {self.init_std}")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden must list positive layer sizes, got {self.hidden}")


REFERENCE_LIMIT = 0.999
"""|ũ*| is clamped to this before atanh in a bounded mean, for a u* on (or past) U's bound."""


class GaussianPolicy(nn.Module):
    """π(δu | x, x*, u*, t) = N(μ(·), diag σ²), μ: (64, 64) Tanh, log σ a free parameter.

    The samples are unbounded and the plant clips u* + δu to U (SPEC §5). With
    ``bound_mean`` the mean is squashed into U; the samples around it stay unbounded.
    """

    def __init__(self, config: PolicyConfig, system: ControlAffineSystem | None = None) -> None:
        super().__init__()
        system = make_system(config.system) if system is None else system
        self.config = config
        self.m = system.m
        self.encoder = ObservationEncoder(system)
        self.net = mlp(self.encoder.features, config.hidden, system.m)
        # A small last layer starts the policy near δu = 0, the open-loop reference.
        last = cast(nn.Linear, self.net[-1])  # mlp() ends in a Linear layer
        nn.init.orthogonal_(last.weight, gain=0.01)
        nn.init.zeros_(last.bias)
        self.log_std = nn.Parameter(torch.full((system.m,), math.log(config.init_std)))

    def _squash_argument(self, features: Tensor, raw: Tensor) -> tuple[Tensor, Tensor]:
        """(raw + atanh ũ*, ũ*) of a bounded mean, ũ* = (u* − c_U) / h_U from the features;
        atanh takes ũ* clamped to ±``REFERENCE_LIMIT``."""
        ref = features[..., self.encoder.u_ref_columns]
        return raw + torch.atanh(ref.clamp(-REFERENCE_LIMIT, REFERENCE_LIMIT)), ref

    def output(self, features: Tensor, raw: Tensor) -> Tensor:
        """δu of the network's output ``raw`` (..., m) at ``features`` (..., 3n + m + 1).

        Unbounded: δu = h_U·raw. Bounded: u* + δu = c_U + h_U·tanh(raw + atanh ũ*), inside U
        for every raw up to rounding (in float32 the sum u* + δu can land one ulp past a bound,
        which the plant's clip removes), and δu ≈ 0 at raw = 0 (the policy still starts at
        the open-loop reference) wherever |ũ*| < ``REFERENCE_LIMIT``; h_U, c_U: U's
        half-width and centre. The gain through the squash is h_U·sech²(·), exactly 0 where
        tanh rounds to ±1 (|raw + atanh ũ*| ≳ 9).
        """
        if not self.config.bound_mean:
            return self.encoder.u_scale * raw
        argument, ref = self._squash_argument(features, raw)
        return self.encoder.u_scale * (torch.tanh(argument) - ref)

    def output_slope(self, features: Tensor, raw: Tensor) -> Tensor:
        """∂δu/∂raw, elementwise (the map is diagonal): (..., m)."""
        if not self.config.bound_mean:
            return self.encoder.u_scale.expand_as(raw)
        argument, _ = self._squash_argument(features, raw)
        return self.encoder.u_scale * (1 - torch.tanh(argument) ** 2)

    def mean(self, x: Tensor, x_ref: Tensor, u_ref: Tensor, t: Tensor) -> Tensor:
        """Deterministic δu = μ(x, x*, u*, t): (N, m)."""
        features = self.encoder(x, x_ref, u_ref, t)
        return self.output(features, self.net(features))

    def std(self) -> Tensor:
        """σ of δu: (m,)."""
        return self.encoder.u_scale * self.log_std.exp()

    def distribution(self, obs: Observation) -> torch.distributions.Normal:
        return torch.distributions.Normal(self.mean(*obs), self.std())

    def forward(self, obs: Observation) -> Tensor:
        """The deterministic controller: the :class:`~cac.eval.controllers.Controller` call."""
        return self.mean(*obs)


class Critic(nn.Module):
    """V(x, x*, u*, t): (128, 128) Tanh → (N,)."""

    def __init__(self, system: ControlAffineSystem, hidden: Sequence[int] = (128, 128)) -> None:
        super().__init__()
        self.encoder = ObservationEncoder(system)
        self.net = mlp(self.encoder.features, hidden, 1)

    def forward(self, obs: Observation) -> Tensor:
        return self.net(self.encoder(*obs)).squeeze(-1)


class FeedbackPolicy(Protocol):
    """δu ~ N(mean(x, x*, u*, t), diag(std²)): what the collector samples and a controller runs.

    :class:`GaussianPolicy` and the C3M controller are both one.
    """

    def mean(self, x: Tensor, x_ref: Tensor, u_ref: Tensor, t: Tensor) -> Tensor: ...

    def std(self) -> Tensor: ...

    def train(self, mode: bool = True) -> Any: ...

    def eval(self) -> Any: ...


class PolicyController:
    """A trained feedback law as an evaluation :class:`~cac.eval.controllers.Controller` (its
    mean action)."""

    def __init__(self, policy: FeedbackPolicy) -> None:
        self.policy = policy
        policy.eval()

    def __call__(self, obs: Observation) -> Tensor:
        with torch.no_grad():
            return self.policy.mean(*(f.float() for f in obs)).to(obs.x.dtype)


def save_policy(
    path: str | Path, policy: GaussianPolicy, extra: dict[str, Any] | None = None
) -> None:
    """Write the actor's config and weights to ``path`` atomically (loadable with weights_only)."""
    save_network(path, "cac-policy", policy.config, policy, extra)


def load_policy(path: str | Path) -> GaussianPolicy:
    """The actor saved by :func:`save_policy`, with clear errors for a missing or foreign file."""
    # load_network returns what the builder made, here a GaussianPolicy.
    return cast(
        GaussianPolicy,
        load_network(path, "cac-policy", "policy", lambda c: GaussianPolicy(PolicyConfig(**c))),
    )
