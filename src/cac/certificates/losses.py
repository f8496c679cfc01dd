"""The CMG loss of Eq. (9) (SPEC §7), shared by CAC and (without entropy) C3M."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import torch
from torch import Tensor

from cac.certificates.ccm import ClosedLoop, Residuals, ccm_residuals
from cac.certificates.metric import MetricFn
from cac.sim.rewards import metric_reward_from

PDForm = Literal["random", "eigen"]


@dataclass(frozen=True)
class CCMLossConfig:
    """Coefficients of Eq. (9)."""

    lam: float = 0.5
    """Contraction rate λ."""
    margin: float = 0.05
    """ε: C_M ≼ −εI and C_W1 ≼ −εI are asked for, not merely ≼ 0."""
    w_ub: float = 10.0
    """Soft upper bound W ≼ w_ub·I, through L_PD(w_ub·I − W)."""
    pd_form: PDForm = "random"
    """L_PD as the paper's random directions z ~ U(−1, 1)ⁿ, or a penalty on negative eigenvalues."""
    pd_directions: int = 8
    """Directions z per state for the random form."""
    beta_M: float = 1e-2
    """β_M of the reward-conditioned entropy weight α(r) = β_M·e^{−r}."""

    def __post_init__(self) -> None:
        if not self.lam > 0:
            raise ValueError(f"lam must be positive, got {self.lam}")
        for name in ("margin", "beta_M"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)}")
        if not self.w_ub > 0:
            raise ValueError(f"w_ub must be positive, got {self.w_ub}")
        if self.pd_form not in ("random", "eigen"):
            raise ValueError(f"pd_form must be 'random' or 'eigen', got {self.pd_form!r}")
        if self.pd_directions < 1:
            raise ValueError(f"pd_directions must be at least 1, got {self.pd_directions}")


def l_pd(
    A: Tensor,
    form: PDForm = "random",
    directions: int = 8,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Penalty on A: (N, k, k) failing to be positive semi-definite → (N,).

    Random form (paper): mean over z ~ U(−1, 1)ᵏ of relu(−zᵀAz). Eigen form: Σ relu(−λᵢ(A)).
    """
    if form == "eigen":
        return torch.relu(-torch.linalg.eigvalsh(0.5 * (A + A.transpose(-1, -2)))).sum(-1)
    z = 2 * torch.rand(A.shape[0], directions, A.shape[-1], generator=generator, dtype=A.dtype) - 1
    quad = torch.einsum("nki,nij,nkj->nk", z, A, z)
    return torch.relu(-quad).mean(-1)


class CCMLoss(NamedTuple):
    total: Tensor
    """Scalar loss to minimise."""
    parts: dict[str, Tensor]
    """Batch mean of each term (pd_M, pd_W1, w2, upper_bound, entropy), still in the graph."""
    residuals: Residuals


def ccm_loss(
    W_fn: MetricFn,
    loop: ClosedLoop,
    x: Tensor,
    error: Tensor,
    config: CCMLossConfig,
    entropy: Tensor | None = None,
    M_reward: Tensor | None = None,
    generator: torch.Generator | None = None,
) -> CCMLoss:
    """Eq. (9): L_PD(−C_M) + L_PD(−C_W1) + Σⱼ‖C_W2ʲ‖_F + L_PD(w_ub·I − W) − α(r)·H.

    x, error δx = x − x*: (N, n). ``entropy`` H: (N,) of the CMG at x (None: no entropy term,
    as for C3M); ``M_reward``: (N, n, n) the frozen metric of the CAC reward r in α(r).
    """
    res = ccm_residuals(W_fn, loop, x, config.lam)
    n, k = res.C_M.shape[-1], res.C_W1.shape[-1]
    eye_n = torch.eye(n, dtype=x.dtype)
    eye_k = torch.eye(k, dtype=x.dtype)

    def pd(A: Tensor) -> Tensor:
        return l_pd(A, config.pd_form, config.pd_directions, generator)

    pd_M = pd(-res.C_M - config.margin * eye_n)
    pd_W1 = pd(-res.C_W1 - config.margin * eye_k)
    w2 = torch.linalg.matrix_norm(res.C_W2).sum(-1)
    upper = pd(config.w_ub * eye_n - res.W)
    total = pd_M + pd_W1 + w2 + upper
    parts = {"pd_M": pd_M, "pd_W1": pd_W1, "w2": w2, "upper_bound": upper}
    if entropy is not None:
        if M_reward is None:
            raise ValueError("the entropy term needs M_reward for α(r)")
        with torch.no_grad():
            alpha = config.beta_M * torch.exp(-metric_reward_from(error, M_reward))
        total = total - alpha * entropy
        parts["entropy"] = entropy
    means = {name: value.mean() for name, value in parts.items()}
    return CCMLoss(total.mean(), means, res)
