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

from cac.checkpoints import load_network, load_payload, save_network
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
    unactuated: tuple[int, ...] = ()
    """Structured W (C3M's design; empty: a free W). The columns of Ŵ for these coordinates
    come from a network of x[unactuated] alone, so the block of W they span does not depend
    on the actuated coordinates. Where B is constant and acts on the other coordinates only,
    that block is the one B⊥ sees, so C_W2 = B⊥ᵀ(∂_b W)B⊥ = 0 by construction (Eq. 5); under
    a learned B̂, only as nearly as B̂ is constant and aligned."""

    def __post_init__(self) -> None:
        if self.n < 1:
            raise ValueError(f"n must be at least 1, got {self.n}")
        if len(set(self.unactuated)) != len(self.unactuated) or not all(
            0 <= i < self.n for i in self.unactuated
        ):
            raise ValueError(f"unactuated must list distinct coordinates of 0 … {self.n - 1}")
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
    columns: Tensor

    def __init__(
        self, config: MetricConfig, x_min: Tensor | None = None, x_max: Tensor | None = None
    ) -> None:
        super().__init__()
        self.config = config
        n = config.n
        self.n = n
        unact = list(config.unactuated)
        act = [i for i in range(n) if i not in unact]
        # Ŵ's columns: those of ``act`` from the body over x, those of ``unact`` from a body over
        # x[unact]; ``columns`` puts them back in coordinate order.
        self.body = mlp(n, config.hidden[:-1], config.hidden[-1])
        self.body.append(nn.Tanh())
        self.mean_head = nn.Linear(config.hidden[-1], n * len(act))
        self.log_std_head = (
            nn.Linear(config.hidden[-1], n * len(act)) if config.stochastic else None
        )
        self.unact_body: nn.Sequential | None = None
        self.unact_mean_head: nn.Linear | None = None
        self.unact_log_std_head: nn.Linear | None = None
        if unact:
            self.unact_body = mlp(len(unact), config.hidden[:-1], config.hidden[-1])
            self.unact_body.append(nn.Tanh())
            self.unact_mean_head = nn.Linear(config.hidden[-1], n * len(unact))
            if config.stochastic:
                self.unact_log_std_head = nn.Linear(config.hidden[-1], n * len(unact))
        for head in (self.log_std_head, self.unact_log_std_head):
            if head is not None:
                nn.init.zeros_(head.weight)
                nn.init.constant_(head.bias, config.init_log_std)
        self.act, self.unact = act, unact
        self.register_buffer("columns", torch.argsort(torch.tensor(act + unact)), persistent=False)
        lo = torch.full((n,), -1.0) if x_min is None else x_min.float()
        hi = torch.full((n,), 1.0) if x_max is None else x_max.float()
        self.register_buffer("x_center", (hi + lo) / 2)
        self.register_buffer("x_scale", (hi - lo) / 2)
        self.register_buffer("eye", torch.eye(n))

    @classmethod
    def for_system(
        cls, system: ControlAffineSystem, structured: bool = False, **options: Any
    ) -> MetricGenerator:
        """A CMG for ``system`` whose input is scaled by the state box X.

        ``structured`` gives C3M's W, whose B⊥ block ignores the actuated coordinates
        (:func:`unactuated_coordinates`)."""
        unactuated = unactuated_coordinates(system) if structured else ()
        config = MetricConfig(system=system.name, n=system.n, unactuated=unactuated, **options)
        return cls(config, system.x_min, system.x_max)

    def distribution(self, x: Tensor) -> tuple[Tensor, Tensor | None]:
        """Mean and log-std of Ŵ, each (N, n, n) (log-std None for a deterministic CMG)."""
        scaled = (x - self.x_center.to(x)) / self.x_scale.to(x)
        h = self.body(scaled)
        parts = [(self.mean_head, self.log_std_head, h, len(self.act))]
        if self.unact_body is not None and self.unact_mean_head is not None:
            hu = self.unact_body(scaled[:, self.unact])
            parts.append((self.unact_mean_head, self.unact_log_std_head, hu, len(self.unact)))
        means = [head(f).reshape(-1, self.n, k) for head, _, f, k in parts]
        mean = self._in_order(means)
        if self.log_std_head is None:
            return mean, None
        log_stds = [
            head(f).clamp(*LOG_STD_RANGE).reshape(-1, self.n, k)
            for _, head, f, k in parts
            if head is not None
        ]
        return mean, self._in_order(log_stds)

    def _in_order(self, blocks: list[Tensor]) -> Tensor:
        """Column blocks (actuated, then unactuated) as one (N, n, n) in coordinate order."""
        if len(blocks) == 1:
            return blocks[0]
        return torch.cat(blocks, dim=-1)[..., self.columns]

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


def unactuated_coordinates(system: ControlAffineSystem, samples: int = 64) -> tuple[int, ...]:
    """The coordinates B never acts on, where B is constant and acts on the others only (then
    B⊥ spans the unactuated axes); a clear error for a system where the structured W does not
    make C_W2 vanish (B varying with x, as the TurtleBot's, or mixing coordinates)."""
    generator = torch.Generator().manual_seed(0)
    x = system.x_min + (system.x_max - system.x_min) * torch.rand(
        samples, system.n, generator=generator
    )
    B = system.B(x)
    if not torch.allclose(B, B[:1].expand_as(B), atol=1e-9):
        raise ValueError(
            f"a structured metric needs a constant B, and {system.name}'s B varies with x"
        )
    acted = B[0].abs().sum(-1) > 0
    if int(acted.sum()) != system.m or int(torch.linalg.matrix_rank(B[0][acted])) != system.m:
        raise ValueError(
            f"a structured metric needs B to act on m = {system.m} coordinates with full rank; "
            f"{system.name}'s B acts on {int(acted.sum())}"
        )
    return tuple(int(i) for i in torch.nonzero(~acted).flatten())


def metric_inverse(W: Tensor) -> Tensor:
    """M = W⁻¹ for symmetric positive definite W: (N, n, n), by a Cholesky solve."""
    L = torch.linalg.cholesky(W)
    eye = torch.eye(W.shape[-1], dtype=W.dtype, device=W.device).expand_as(W)
    return torch.cholesky_solve(eye, L)


def constant_metric(n: int, scale: float = 1.0) -> Callable[[Tensor], Tensor]:
    """The metric field x ↦ s·I: (N, n) → (N, n, n), the same at every state (the fixed-metric
    control's reward, the identity ablation of the certificate penalty)."""
    return diagonal_metric(torch.full((n,), float(scale), dtype=torch.float64))


def diagonal_metric(diagonal: Tensor) -> Callable[[Tensor], Tensor]:
    """The metric field x ↦ diag(d): (N, n) → (N, n, n), the same at every state. d: (n,) > 0,
    cast to x's dtype (keep it in float64 so that a float64 x sees it exactly)."""
    n = diagonal.shape[0]

    def field(x: Tensor) -> Tensor:
        return torch.diag(diagonal.to(x)).expand(x.shape[0], n, n)

    return field


def save_metric(
    path: str | Path,
    cmg: MetricGenerator,
    lam: float | None = None,
    extra: dict[str, Any] | None = None,
) -> None:
    """Write the CMG's config and weights to ``path`` atomically (loadable with weights_only),
    with ``lam``, the contraction rate λ it was trained at, if known."""
    save_network(path, "cac-metric", cmg.config, cmg, {**(extra or {}), "lam": lam})


def metric_lam(path: str | Path) -> float | None:
    """The λ the metric at ``path`` was trained at; None for a file saved without it."""
    lam = load_payload(path, "cac-metric", "metric")["extra"].get("lam")
    return None if lam is None else float(lam)


def load_metric(path: str | Path) -> MetricGenerator:
    """The CMG saved by :func:`save_metric`, with clear errors for a missing or foreign file."""
    # load_network returns what the builder made, here a MetricGenerator.
    return cast(
        MetricGenerator,
        load_network(path, "cac-metric", "metric", lambda c: MetricGenerator(MetricConfig(**c))),
    )
