"""A contraction metric fitted to one fixed feedback law: the certificate of a trained policy.

CAC's CMG learns its metric alongside a policy that keeps changing; the metric it saves was
last trained on rollouts of earlier policies. Here the policy and the model are frozen and only
the metric learns, on states the policy visits, so the question asked is the certificate's own:
does *some* metric make C_M ≺ 0 (Eq. 3) along this closed loop? Any trained controller can be
asked (PPO's and C3M's too), which is what separates a policy that contracts from a metric
that fails to show it. Only C_M is fitted: C_W1 and C_W2 (Eq. 4–5) ask that *every* gain be
certifiable, which says nothing about this one.

The loss is relu(r + ε) + L_PD(w_ub·I − W), r the largest eigenvalue of C_M taken in the metric
(:func:`~cac.certificates.losses.in_the_metric`, a rate in 1/s): r < 0 iff C_M ≺ 0, and no
constant rescaling of W changes it. A factor c(x) that grows along the flow does lower r (by
ċ/c), and within W's bounds a metric can borrow rate that way for a while, so a fraction of
states with C_M ≺ 0 is a pointwise diagnostic, not a proof that the loop contracts; the
report's ``W_span`` says how far the metric stretches over the states.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from cac.certificates.ccm import LOOPS, ClosedLoop, FeedbackFn, ccm_residuals, closed_loop
from cac.certificates.losses import CMG_GRAD_CLIP, in_the_metric, l_pd
from cac.certificates.metric import MetricFn, MetricGenerator
from cac.sim.tracking import Observation
from cac.systems.base import ControlAffineSystem


@dataclass(frozen=True)
class MetricFitConfig:
    """How the metric is fitted: Adam on minibatches of the fixed states."""

    steps: int = 1000
    batch: int = 1024
    lr: float = 1e-3
    margin: float = 0.05
    """ε (1/s): r ≤ −ε is asked for, not merely r < 0."""
    w_ub: float = 10.0
    """Soft upper bound W ≼ w_ub·I."""
    loop: str = "smooth"
    """The closed loop fitted: ``smooth`` or ``applied`` (:data:`~cac.certificates.ccm.LOOPS`)."""

    def __post_init__(self) -> None:
        if self.loop not in LOOPS:
            raise ValueError(f"loop must be one of {', '.join(LOOPS)}, got {self.loop!r}")
        for name in ("steps", "batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("lr", "w_ub"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not self.margin >= 0:
            raise ValueError(f"margin must be non-negative, got {self.margin}")


STILL_RISING = 0.01
"""A fit whose C_M ≺ 0 fraction grew by this much over its last quarter of steps is reported
as still rising (:func:`still_rising`; ``cac certify`` then suggests more ``--fit-steps``)."""


@dataclass(frozen=True)
class MetricFit:
    """What the fit did: its steps and states, and on those states its loss and C_M ≺ 0
    fraction before and after; ``trace`` holds (step, fraction) after each quarter of the
    steps (fewer than 4 steps: after each step), so a fit still gaining at its end
    (:func:`still_rising`) can be told from one that has levelled off."""

    steps: int
    states: int
    loss_before: float
    loss_after: float
    fraction_before: float
    fraction_after: float
    trace: tuple[tuple[int, float], ...]


def still_rising(trace: Sequence[Sequence[float]]) -> bool:
    """Whether a fit's ``trace`` of (step, fraction) gained :data:`STILL_RISING` or more over
    its last quarter of steps."""
    return len(trace) >= 2 and trace[-1][1] - trace[-2][1] >= STILL_RISING


def reshuffled_batches(size: int, batch: int, generator: torch.Generator) -> Iterator[Tensor]:
    """Indices of ``batch`` of ``size`` items, endlessly: each pass a new permutation drawn from
    ``generator`` when the next batch is asked for, the remainder of a pass dropped."""
    order, cursor = torch.empty(0, dtype=torch.long), 0
    while True:
        if cursor + batch > order.shape[0]:
            order, cursor = torch.randperm(size, generator=generator), 0
        yield order[cursor : cursor + batch]
        cursor += batch


def fresh_metric(system: ControlAffineSystem, seed: int) -> MetricGenerator:
    """A new deterministic metric for ``system`` whose weights are drawn from ``seed`` (the
    global generator's state is left as it was)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return MetricGenerator.for_system(system, stochastic=False)


def feedback_metric_loss(
    W_fn: MetricFn, loop: ClosedLoop, x: Tensor, lam: float, margin: float, w_ub: float
) -> tuple[Tensor, Tensor]:
    """Per-state loss relu(r + ε) + L_PD(w_ub·I − W) (eigenvalue form), and r, the largest
    eigenvalue of C_M taken in the metric (r < 0 iff C_M ≺ 0): x: (N, n) → (N,), (N,)."""
    res = ccm_residuals(W_fn, loop, x, lam)
    rate = torch.linalg.eigvalsh(in_the_metric(res))[..., -1]
    eye = torch.eye(x.shape[-1], dtype=x.dtype)
    return torch.relu(rate + margin) + l_pd(w_ub * eye - res.W, "eigen"), rate


def fit_feedback_metric(
    cmg: MetricGenerator,
    model: ControlAffineSystem,
    states: Observation,
    feedback: FeedbackFn | None,
    lam: float,
    config: MetricFitConfig,
    generator: torch.Generator,
) -> MetricFit:
    """Train ``cmg``'s mean metric in place so that C_M ≺ 0 at rate λ along the closed loop of
    ``model`` and the frozen ``feedback`` (None: δu = 0) at ``states`` (fields (P, ·)), the
    smooth loop or the one the plant applies (``config.loop``).

    The model's terms and the feedback's u and K are computed once; the minibatches come from
    :func:`reshuffled_batches` of ``generator``.
    """
    x, x_ref, u_ref, t = (field.float() for field in states)
    size = x.shape[0]
    loop = closed_loop(model, x, x_ref, u_ref, feedback, t).detached()
    if config.loop == "applied":
        loop = loop.applied(model)

    def evaluate() -> tuple[float, float]:
        with torch.no_grad():
            loss, rate = feedback_metric_loss(cmg.W, loop, x, lam, config.margin, config.w_ub)
        return float(loss.mean()), float((rate < 0).float().mean())

    loss_before, fraction_before = evaluate()
    optimiser = torch.optim.Adam(cmg.parameters(), lr=config.lr)
    batches = reshuffled_batches(size, min(config.batch, size), generator)
    quarters = {config.steps * q // 4 for q in range(1, 4)} - {0, config.steps}
    trace: list[tuple[int, float]] = []
    for step in range(1, config.steps + 1):
        idx = next(batches)
        part = ClosedLoop(*(term[idx] for term in loop))
        loss, _ = feedback_metric_loss(cmg.W, part, x[idx], lam, config.margin, config.w_ub)
        total = loss.mean()
        if not torch.isfinite(total):
            raise RuntimeError("the metric fit's loss became non-finite; lower its lr (--fit-lr)")
        optimiser.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(cmg.parameters(), CMG_GRAD_CLIP)
        optimiser.step()
        if step in quarters:
            trace.append((step, evaluate()[1]))
    loss_after, fraction_after = evaluate()
    trace.append((config.steps, fraction_after))
    return MetricFit(
        config.steps, size, loss_before, loss_after, fraction_before, fraction_after, tuple(trace)
    )
