"""How well a metric certifies contraction: statistics of the CCM conditions on given states.

Pure functions of states, a model, a metric and a feedback law; the experiment that gathers
the states a controller visits is :mod:`cac.experiments.certify`.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from cac.certificates.ccm import ClosedLoop, FeedbackFn, ccm_residuals, closed_loop
from cac.certificates.metric import MetricGenerator
from cac.sim.references import uniform
from cac.sim.tracking import Observation
from cac.systems.base import ControlAffineSystem


def uniform_states(system: ControlAffineSystem, count: int, seed: int) -> Observation:
    """x ~ U(X); x* = clip_X(x − e), e ~ U(Xₑ); u* ~ U(0.75·U); t ~ U(0, 1)."""
    generator = torch.Generator().manual_seed(seed)
    x = uniform(system.x_min, system.x_max, count, generator)
    e = uniform(system.xe_min, system.xe_max, count, generator)
    x_ref = torch.clamp(x - e, system.x_min, system.x_max)
    clip = system.spec.ref_clip
    u_ref = uniform(clip * system.u_min, clip * system.u_max, count, generator)
    t = torch.rand(count, 1, generator=generator)
    return Observation(x, x_ref, u_ref, t)


def _quantiles(values: Tensor) -> dict[str, float]:
    q = torch.quantile(values.double(), torch.tensor([0.5, 0.95], dtype=torch.float64))
    return {"median": float(q[0]), "p95": float(q[1])}


def conditions(system: ControlAffineSystem) -> tuple[str, ...]:
    """The CCM conditions that apply to ``system``: C_M alone where it is driftless."""
    return ("C_M",) if system.spec.driftless else ("C_M", "C_W1", "C_W2")


def closed_loop_rate(loop: ClosedLoop) -> Tensor:
    """max Re λ(A + BK): (N,), the local rate of the closed loop's Jacobian; the loop contracts
    at rate λ in the Euclidean metric of its eigenbasis only where this is below −λ."""
    eig = torch.linalg.eigvals(loop.A + loop.B @ loop.K)
    return eig.real.max(dim=-1).values


def condition_stats(
    model: ControlAffineSystem,
    cmg: MetricGenerator,
    states: Observation,
    policy: FeedbackFn | None,
    lam: float,
) -> dict[str, Any]:
    """Fractions of states where C_M ≺ 0 (at λ and at λ/10) and C_W1 ≺ 0 hold, their largest
    eigenvalues, ‖C_W2‖, and how often the closed loop's Jacobian A + BK has all eigenvalues'
    real parts below −λ. ``conditions`` names those that apply (C_M alone without drift).
    ``W_span``: max over states of λ_max(W) ÷ min of λ_min(W), how far the metric stretches (a
    metric that varies a lot can show C_M ≺ 0 pointwise by growing along the flow).

    ``C_M_attainable_fraction``: states where *some* gain K would make C_M ≺ 0 at λ with this
    metric and this control u. The part of C_M along the columns of W·B⊥, which span the null
    space of (MB)ᵀ, does not depend on K; by Finsler's lemma a K exists iff that part,
    (WB⊥)ᵀC_M(WB⊥), is ≺ 0. Where C_M ≺ 0 fails but this holds, the policy's gains are to
    blame; where this fails too, the metric (or λ) is.

    Every figure above is the smooth loop's (Eq. 3 with the policy's unclipped u and its gain
    K). ``C_M_applied_negative_fraction`` takes C_M ≺ 0 on the loop the plant runs
    (:meth:`~cac.certificates.ccm.ClosedLoop.applied`: u clipped to U, no gain on a saturated
    input), and ``saturated_fraction`` counts the states where some input saturates. Where the
    two certificates differ, the smooth one certifies gains the plant does not apply. The clip
    to X is left out of both; :func:`realised_contraction` accounts for it."""
    x, x_ref, u_ref, t = (field.float() for field in states)
    loop = closed_loop(model, x, x_ref, u_ref, policy, t).detached()
    applied = loop.applied(model)
    with torch.no_grad():
        res = ccm_residuals(cmg.W, loop, x, lam)
        slow = ccm_residuals(cmg.W, loop, x, lam / 10)
        plant = ccm_residuals(cmg.W, applied, x, lam)

    def largest(C: Tensor) -> Tensor:
        return torch.linalg.eigvalsh(0.5 * (C + C.transpose(-1, -2)))[..., -1]

    top_M, top_W1 = largest(res.C_M), largest(res.C_W1)
    gain_free = res.W @ loop.B_perp  # (N, n, n − m)
    top_free = largest(gain_free.transpose(-1, -2) @ res.C_M @ gain_free)
    w2 = torch.linalg.matrix_norm(res.C_W2).sum(-1)
    W_eig = torch.linalg.eigvalsh(res.W)
    rate = closed_loop_rate(loop)
    return {
        "states": int(x.shape[0]),
        "conditions": list(conditions(model)),
        "C_M_negative_fraction": float((top_M < 0).float().mean()),
        "C_M_negative_fraction_lam_over_10": float((largest(slow.C_M) < 0).float().mean()),
        "C_M_attainable_fraction": float((top_free < 0).float().mean()),
        "C_M_applied_negative_fraction": float((largest(plant.C_M) < 0).float().mean()),
        "saturated_fraction": float((applied.u != loop.u).any(-1).float().mean()),
        "C_W1_negative_fraction": float((top_W1 < 0).float().mean()),
        "C_M_max_eig": _quantiles(top_M),
        "C_W1_max_eig": _quantiles(top_W1),
        "C_W2_fro": _quantiles(w2),
        "closed_loop_contracting_fraction": float((rate < -lam).float().mean()),
        "closed_loop_max_real_eig": _quantiles(rate),
        "W_span": float(W_eig[:, -1].max() / W_eig[:, 0].min()),
    }


def realised_contraction(
    model: ControlAffineSystem,
    cmg: MetricGenerator | None,
    trajectory: Observation,
    steps: Tensor,
    policy: FeedbackFn | None,
    dt: float,
    lam: float,
) -> dict[str, Any]:
    """The contraction the closed loop realises over whole episodes, which a pointwise
    C_M ≺ 0 only bounds: the simulator's step linearised along each episode (Euler,
    Φₖ₊₁ = Dₖ(I + dt·Jₖ)Φₖ, Jₖ = A + BK at the applied control clip_U(u), with K's rows zero
    where clip_U saturates, and Dₖ zero on the coordinates the clip to X holds at a bound,
    one elsewhere), then the worst-case gain over the episode,
    Euclidean σ_max(Φ_T) and in the metric σ_max(L_T⁻¹Φ_T L₀) with W = LLᵀ (‖δx‖_M =
    ‖L⁻¹δx‖). The realised rate is −ln(gain) / (T·dt); C_M ≺ 0 along an episode promises about
    λ in the metric (exactly λ for the continuous loop), and the Euclidean rate needs no metric.

    trajectory: fields (E, K, ·), the observations at the K ≥ max(steps) + 1 steps of E
    episodes; steps: (E,) the controller's steps T in each (T ≥ 1). Returns the rates' median
    and 5th percentile, and the fraction of episodes at λ or faster, Euclidean and, with
    ``cmg``, in its metric.
    """
    x, x_ref, u_ref, t = (field.float() for field in trajectory)
    E, n = x.shape[0], x.shape[-1]
    if int(steps.min()) < 1 or x.shape[1] <= int(steps.max()):
        raise ValueError("every episode needs at least one step and its final state")
    Phi = torch.eye(n).expand(E, n, n).clone()
    # σ_max(cΦ) = c·σ_max(Φ): Φ is kept at unit norm and log c carried aside, so a loop that
    # expands fast (a high-gain policy) overflows neither float32 nor the rate.
    log_scale = torch.zeros(E, dtype=torch.float64)
    for k in range(int(steps.max())):
        loop = closed_loop(model, x[:, k], x_ref[:, k], u_ref[:, k], policy, t[:, k])
        loop = loop.detached().applied(model)
        # The step clips to X: a coordinate it holds at a bound forgets its perturbation.
        bounds = model.bounds(x[:, k])
        ahead = model.wrap(x[:, k] + dt * loop.xdot)
        inside = ((ahead >= bounds.x_min) & (ahead <= bounds.x_max)).to(loop.K.dtype)
        step = inside[..., None] * (torch.eye(n) + dt * (loop.A + loop.B @ loop.K))
        Phi = torch.where((k < steps)[:, None, None], step @ Phi, Phi)
        norm = torch.linalg.matrix_norm(Phi)
        scale = torch.where(norm > 0, norm, torch.ones_like(norm))  # Φ = 0 stays 0
        Phi = Phi / scale[:, None, None]
        log_scale += torch.log(scale).double()
    duration = steps.double() * dt

    def figures(gain: Tensor) -> dict[str, Any]:
        rate = -(torch.log(gain.double()) + log_scale) / duration
        low = torch.quantile(rate.double(), 0.05)
        return {
            "rate_median": float(rate.median()),
            "rate_p05": float(low),
            "fraction_at_lam": float((rate >= lam).float().mean()),
        }

    report = {"episodes": E, "euclidean": figures(torch.linalg.matrix_norm(Phi, ord=2))}
    if cmg is not None:
        with torch.no_grad():
            first = torch.linalg.cholesky(cmg.W(x[:, 0]))
            last = torch.linalg.cholesky(cmg.W(x[torch.arange(E), steps]))
            gain = torch.linalg.solve_triangular(last, Phi @ first, upper=False)
        report["metric"] = figures(torch.linalg.matrix_norm(gain, ord=2))
    return report
