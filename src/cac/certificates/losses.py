"""The CMG loss of Eq. (9) (SPEC §7), shared by CAC and (without entropy) C3M."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import torch
from torch import Tensor

from cac.certificates.ccm import ClosedLoop, Residuals, ccm_residuals
from cac.certificates.metric import MetricFn
from cac.sim.rewards import RewardForm, metric_reward_from

MAX_LAM = 1000.0
"""The largest contraction rate λ (1/s) a config accepts."""

PDForm = Literal["random", "eigen", "max", "c3m"]
PD_FORMS = ("random", "eigen", "max", "c3m")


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
    """L_PD of A ≽ 0: ``random`` (the paper: mean over z ~ U(−1, 1)ᵏ of relu(−zᵀAz)),
    ``eigen`` (Σᵢ relu(−λᵢ(A))), ``max`` (relu(−λ_min(A)): the largest violation), or ``c3m``
    (unit directions, mean of relu(−zᵀAz) over the violating ones only)."""
    pd_directions: int = 8
    """Directions z per state for the ``random`` and ``c3m`` forms."""
    w2_squared: bool = False
    """Σⱼ‖C_W2ʲ‖²_F (as C3M) instead of the paper's Σⱼ‖C_W2ʲ‖_F, whose gradient does not
    shrink as C_W2 → 0 and dominates the other terms (SPEC §13.1)."""
    beta_M: float = 1e-2
    """β_M of the reward-conditioned entropy weight α(r) = β_M·e^{−r}."""
    relative_C_M: bool = False
    """Take C_M's term in the metric: L_PD(−LᵀC_M L − εI) with W = LLᵀ, whose eigenvalues are
    those of W·C_M, the rates (d/dt δxᵀMδx)/(δxᵀMδx) + 2λ along the generalised eigenvectors.
    False (Eq. 9) takes L_PD(−C_M − εI), which a metric lowers by weighing a slowly contracting
    direction less; in the metric, an eigenvalue μ of A + BK with Re μ > −λ violates by at least
    2(Re μ + λ) whatever constant M is (``benchmarks/results/cmg_freeze.md``). The sign of each
    eigenvalue, so the certificate C_M ≺ 0, is the same in both (Sylvester's law of inertia).
    Off by default: on the TurtleBot's ``paper`` preset it made the metric more anisotropic and
    the tracking worse (validation MAUC 16.6 against 6.6 at update 1 500, 3 seeds)."""

    def __post_init__(self) -> None:
        # A rate beyond 1/dt for any dt ≥ 1 ms means nothing to a sampled controller, and
        # 2λ·W overflows float32 long before λ stops being finite.
        if not 0 < self.lam <= MAX_LAM:
            raise ValueError(f"lam must lie in (0, {MAX_LAM:g}], got {self.lam:g}")
        for name in ("margin", "beta_M"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)}")
        if not self.w_ub > 0:
            raise ValueError(f"w_ub must be positive, got {self.w_ub}")
        if self.pd_form not in PD_FORMS:
            raise ValueError(f"pd_form must be one of {', '.join(PD_FORMS)}, got {self.pd_form!r}")
        if self.pd_directions < 1:
            raise ValueError(f"pd_directions must be at least 1, got {self.pd_directions}")


CMG_GRAD_CLIP = 10.0
"""Gradient-norm clip of every step that trains a metric (CAC's CMG, C3M, a fitted metric)."""


def in_the_metric(res: Residuals) -> Tensor:
    """C_M taken in the metric, LᵀC_M L with W = LLᵀ: (N, n, n), symmetric. Its eigenvalues are
    those of W·C_M, the rates (d/dt δxᵀMδx)/(δxᵀMδx) + 2λ along the generalised eigenvectors
    (1/s), unchanged when W is multiplied by a constant (not by a factor c(x), which adds
    −ċ/c); their signs are those of C_M's (Sylvester's law of inertia)."""
    L = torch.linalg.cholesky(res.W)
    C = L.transpose(-1, -2) @ res.C_M @ L
    return 0.5 * (C + C.transpose(-1, -2))


def l_pd(
    A: Tensor,
    form: PDForm = "random",
    directions: int = 8,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Penalty on A: (N, k, k) failing to be positive semi-definite → (N,).

    ``random`` (paper): mean over z ~ U(−1, 1)ᵏ of relu(−zᵀAz). ``eigen``: Σᵢ relu(−λᵢ(A)).
    ``max``: relu(−λ_min(A)). ``c3m``: z uniform on the unit sphere, mean of relu(−zᵀAz) over
    the directions where it is positive (zero where none is), so that a violation confined to a
    few directions is not averaged away.
    """
    if form in ("eigen", "max"):
        eig = torch.linalg.eigvalsh(0.5 * (A + A.transpose(-1, -2)))
        return torch.relu(-eig).sum(-1) if form == "eigen" else torch.relu(-eig[..., 0])
    shape = (A.shape[0], directions, A.shape[-1])
    if form == "c3m":
        z = torch.randn(shape, generator=generator, dtype=A.dtype)
        z = z / z.norm(dim=-1, keepdim=True)
    else:
        z = 2 * torch.rand(shape, generator=generator, dtype=A.dtype) - 1
    violation = torch.relu(-torch.einsum("nki,nij,nkj->nk", z, A, z))
    if form == "random":
        return violation.mean(-1)
    count = (violation > 0).sum(-1)
    return violation.sum(-1) / count.clamp_min(1)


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
    driftless: bool = False,
    reward_form: RewardForm = "squared",
) -> CCMLoss:
    """Eq. (9): L_PD(−C_M) + L_PD(−C_W1) + Σⱼ‖C_W2ʲ‖_F + L_PD(w_ub·I − W) − α(r)·H (C_M taken
    in the metric with ``config.relative_C_M``).

    x, error δx = x − x*: (N, n). ``entropy`` H: (N,) of the CMG at x (None: no entropy term,
    as for C3M); ``M_reward``: (N, n, n) the frozen metric of the CAC reward r in α(r).
    ``driftless`` (f ≡ 0, :attr:`~cac.systems.base.SystemSpec.driftless`) drops the C_W1 and
    C_W2 terms: C_W1 = 2λ·B⊥ᵀWB⊥ ≻ 0 for every W there, so they cannot be met.
    """
    res = ccm_residuals(W_fn, loop, x, config.lam)
    n, k = res.C_M.shape[-1], res.C_W1.shape[-1]
    eye_n = torch.eye(n, dtype=x.dtype)
    eye_k = torch.eye(k, dtype=x.dtype)

    def pd(A: Tensor) -> Tensor:
        return l_pd(A, config.pd_form, config.pd_directions, generator)

    # The terms are drawn and summed in Eq. (9)'s order. A driftless system skips pd_W1's
    # draw, so with the random-direction forms (pd_form "random", "c3m") the later terms'
    # directions differ from those of the same generator on a system with drift.
    C_M = in_the_metric(res) if config.relative_C_M else res.C_M
    parts = {"pd_M": pd(-C_M - config.margin * eye_n)}
    if not driftless:
        norms = torch.linalg.matrix_norm(res.C_W2)
        parts["pd_W1"] = pd(-res.C_W1 - config.margin * eye_k)
        parts["w2"] = (norms.square() if config.w2_squared else norms).sum(-1)
    parts["upper_bound"] = pd(config.w_ub * eye_n - res.W)
    total = sum(parts.values(), torch.zeros(()))
    if entropy is not None:
        if M_reward is None:
            raise ValueError("the entropy term needs M_reward for α(r)")
        with torch.no_grad():
            alpha = config.beta_M * torch.exp(-metric_reward_from(error, M_reward, reward_form))
        total = total - alpha * entropy
        parts["entropy"] = entropy
    means = {name: value.mean() for name, value in parts.items()}
    return CCMLoss(total.mean(), means, res)
