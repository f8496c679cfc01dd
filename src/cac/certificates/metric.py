"""The contraction metric generator (CMG) M_χ (paper §3.2; SPEC §7).

x → MLP (128, 128) Tanh → a Gaussian over Ŵ ∈ R^{n×n} (mean and log-std heads), and
W = ŴᵀŴ + w_lb·I, so W ≻ w_lb·I by construction. M = W⁻¹ is computed by a Cholesky solve.
A deterministic CMG (no log-std head) is the metric of C3M.

The generator takes the state x itself as input, so that ∂W/∂x is the true derivative the CCM
conditions need (fault §12.1 avoided).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import torch
from torch import Tensor, nn

from cac.checkpoints import load_network, save_network
from cac.models.mlp import mlp
from cac.systems.base import ControlAffineSystem

LOG_STD_RANGE = (-6.0, 1.0)
"""Clamp of the log-std head: keeps the entropy bounded and samples finite."""

MetricFn = Callable[[Tensor], Tensor]
"""A batched metric function x: (N, n) → W(x): (N, n, n), row i depending only on x[i]."""


@dataclass(frozen=True)
class MetricConfig:
    """Shape of a CMG, saved with its weights."""

    system: str
    n: int
    hidden: tuple[int, ...] = (128, 128)
    w_lb: float = 0.1
    """Lower bound of W: W = ŴᵀŴ + w_lb·I."""
    stochastic: bool = True
    """Gaussian over Ŵ (CAC); False gives a deterministic metric (C3M)."""
    init_log_std: float = -1.0
    """Initial bias of the log-std head."""

    def __post_init__(self) -> None:
        if self.n < 1:
            raise ValueError(f"n must be at least 1, got {self.n}")
        if not self.w_lb > 0:
            raise ValueError(f"w_lb must be positive, got {self.w_lb}")
        lo, hi = LOG_STD_RANGE
        if not lo <= self.init_log_std <= hi:
            raise ValueError(f"init_log_std must lie in [{lo}, {hi}], got {self.init_log_std}")


class MetricGenerator(nn.Module):
    """M_χ: x: (N, n) → Gaussian over Ŵ: (N, n, n); W = ŴᵀŴ + w_lb·I (SPEC §7)."""

    # Registered buffers, declared so that they type as tensors rather than modules.
    x_center: Tensor
    x_scale: Tensor
    eye: Tensor

    def __init__(
        self, config: MetricConfig, x_min: Tensor | None = None, x_max: Tensor | None = None
    ) -> None:
        super().__init__()
        self.config = config
        n = config.n
        self.n = n
        self.body = mlp(n, config.hidden[:-1], config.hidden[-1])
        self.body.append(nn.Tanh())
        self.mean_head = nn.Linear(config.hidden[-1], n * n)
        self.log_std_head = nn.Linear(config.hidden[-1], n * n) if config.stochastic else None
        if self.log_std_head is not None:
            nn.init.zeros_(self.log_std_head.weight)
            nn.init.constant_(self.log_std_head.bias, config.init_log_std)
        lo = torch.full((n,), -1.0) if x_min is None else x_min.float()
        hi = torch.full((n,), 1.0) if x_max is None else x_max.float()
        self.register_buffer("x_center", (hi + lo) / 2)
        self.register_buffer("x_scale", (hi - lo) / 2)
        self.register_buffer("eye", torch.eye(n))

    @classmethod
    def for_system(cls, system: ControlAffineSystem, **options: Any) -> MetricGenerator:
        """A CMG for ``system`` whose input is scaled by the state box X."""
        config = MetricConfig(system=system.name, n=system.n, **options)
        return cls(config, system.x_min, system.x_max)

    def _features(self, x: Tensor) -> Tensor:
        return self.body((x - self.x_center.to(x)) / self.x_scale.to(x))

    def distribution(self, x: Tensor) -> tuple[Tensor, Tensor | None]:
        """Mean and log-std of Ŵ, each (N, n, n) (log-std None for a deterministic CMG)."""
        h = self._features(x)
        mean = self.mean_head(h).reshape(-1, self.n, self.n)
        if self.log_std_head is None:
            return mean, None
        log_std = self.log_std_head(h).clamp(*LOG_STD_RANGE).reshape(-1, self.n, self.n)
        return mean, log_std

    def W_from(self, W_hat: Tensor) -> Tensor:
        """W = ŴᵀŴ + w_lb·I: (N, n, n) → (N, n, n)."""
        return W_hat.transpose(-1, -2) @ W_hat + self.config.w_lb * self.eye.to(W_hat)

    def W(self, x: Tensor) -> Tensor:
        """W(x) of the mean Ŵ: (N, n) → (N, n, n)."""
        return self.W_from(self.distribution(x)[0])

    def sampler(self, x: Tensor, generator: torch.Generator | None = None) -> MetricFn:
        """A reparameterised sample Ŵ = μ(·) + σ(·)∘ξ with the noise ξ: (N, n, n) drawn once.

        The returned function of x can be differentiated along x (Lie derivatives) and its
        output back-propagates to the CMG parameters. A deterministic CMG returns :meth:`W`.
        """
        if self.log_std_head is None:
            return self.W
        noise = torch.randn(x.shape[0], self.n, self.n, generator=generator, dtype=x.dtype)

        def sample(x_: Tensor) -> Tensor:
            mean, log_std = self.distribution(x_)
            assert log_std is not None  # a stochastic CMG always has a log-std head
            return self.W_from(mean + log_std.exp() * noise)

        return sample

    def field_sample(self, generator: torch.Generator | None = None) -> tuple[Tensor, MetricFn]:
        """One sampled metric field W(x) = W_from(μ(x) + σ(x)∘ξ) with a single ξ: (n, n) shared
        by every x (a whole metric drawn from M_χ, for a freeze phase of the reward).

        Returns ξ (to checkpoint) and the field; a deterministic CMG gives zeros and :meth:`W`.
        """
        noise = torch.randn(self.n, self.n, generator=generator)
        if self.log_std_head is None:
            return torch.zeros_like(noise), self.W
        return noise, self.field_with(noise)

    def field_with(self, noise: Tensor) -> MetricFn:
        """The metric field of a given ξ: (n, n) (see :meth:`field_sample`)."""

        def field(x: Tensor) -> Tensor:
            mean, log_std = self.distribution(x)
            if log_std is None:
                return self.W_from(mean)
            return self.W_from(mean + log_std.exp() * noise.to(x))

        return field

    def entropy(self, x: Tensor) -> Tensor:
        """Differential entropy H of the Gaussian over Ŵ: (N, n) → (N,); zero if deterministic."""
        _, log_std = self.distribution(x)
        if log_std is None:
            return x.new_zeros(x.shape[0])
        return log_std.sum(dim=(-1, -2)) + 0.5 * self.n * self.n * (1.0 + math.log(2 * math.pi))

    def M(self, x: Tensor) -> Tensor:
        """M = W⁻¹ of the mean W by a Cholesky solve: (N, n) → (N, n, n)."""
        return metric_inverse(self.W(x))


def metric_inverse(W: Tensor) -> Tensor:
    """M = W⁻¹ for symmetric positive definite W: (N, n, n), by a Cholesky solve."""
    L = torch.linalg.cholesky(W)
    eye = torch.eye(W.shape[-1], dtype=W.dtype, device=W.device).expand_as(W)
    return torch.cholesky_solve(eye, L)


def save_metric(
    path: str | Path, cmg: MetricGenerator, extra: dict[str, Any] | None = None
) -> None:
    """Write the CMG's config and weights to ``path`` atomically (loadable with weights_only)."""
    save_network(path, "cac-metric", cmg.config, cmg, extra)


def load_metric(path: str | Path) -> MetricGenerator:
    """The CMG saved by :func:`save_metric`, with clear errors for a missing or foreign file."""
    # load_network returns what the builder made, here a MetricGenerator.
    return cast(
        MetricGenerator,
        load_network(path, "cac-metric", "metric", lambda c: MetricGenerator(MetricConfig(**c))),
    )
