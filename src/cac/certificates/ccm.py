"""Control contraction metric residuals C_M, C_W1, C_W2ʲ (paper Eq. 3–5; SPEC §7).

Everything here is a pure function of a metric function W(·), a control-affine model (a true
system or a learned one: the same interface), an optional feedback policy and the batch
(x, x*, u*). Jacobians come from ``torch.func`` (vmap of jacrev) and Lie derivatives of W from a
JVP of the metric function with respect to its input x; nothing loops over the batch or over
matrix entries.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor
from torch.func import jacrev, jvp, vmap

from cac.certificates.metric import MetricFn, metric_inverse
from cac.sim.step_rule import clip_control
from cac.systems.base import ControlAffineSystem
from cac.systems.derivatives import batched_jacobian

FeedbackFn = Callable[[Tensor, Tensor, Tensor, Tensor], Tensor]
"""δu = π(x, x*, u*, t): (N, n), (N, n), (N, m), (N, 1) → (N, m), rows independent."""


class ClosedLoop(NamedTuple):
    """The model and the controller around a batch of states: everything the residuals need."""

    f: Tensor
    """f(x): (N, n)."""
    B: Tensor
    """B(x): (N, n, m)."""
    B_perp: Tensor
    """Orthonormal basis of the null space of Bᵀ: (N, n, n − m)."""
    df_dx: Tensor
    """∂f/∂x: (N, n, n)."""
    dB_dx: Tensor
    """∂B/∂x: (N, n, m, n); [:, :, j, :] is ∂bⱼ/∂x."""
    u: Tensor
    """Full control u = u* + δu: (N, m)."""
    K: Tensor
    """K = ∂u/∂x with x*, u* fixed: (N, m, n)."""

    @property
    def A(self) -> Tensor:
        """A = ∂f/∂x + Σⱼ uⱼ ∂bⱼ/∂x: (N, n, n)."""
        return self.df_dx + torch.einsum("nimk,nm->nik", self.dB_dx, self.u)

    @property
    def xdot(self) -> Tensor:
        """ẋ = f(x) + B(x)u: (N, n)."""
        return self.f + torch.einsum("nij,nj->ni", self.B, self.u)

    def detached(self) -> ClosedLoop:
        """The same terms cut from the autograd graph (for a frozen model and policy)."""
        return ClosedLoop(*(t.detach() for t in self))

    def applied(self, system: ControlAffineSystem) -> ClosedLoop:
        """The loop as the plant runs it: u clipped to ``system``'s U, and K's rows zero for
        the inputs the clip saturates (:func:`applied_control`)."""
        u, K = applied_control(system, self.u, self.K)
        return self._replace(u=u, K=K)


LOOPS = ("smooth", "applied")
"""The closed loops a certificate can be taken on: ``smooth`` (the policy's u and K = ∂u/∂x,
Eq. 3 as written) or ``applied`` (the control the plant applies, clip_U(u), whose gain is zero
for a saturated input; :meth:`ClosedLoop.applied`)."""


def applied_control(system: ControlAffineSystem, u: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """clip_U(u) and its gain ∂clip_U(u)/∂x = diag(1[u inside U])·K. u: (..., m), K: (..., m, n).

    The simulator clips every command to U (``cac.sim.step_rule.clip_control``), so where an
    input saturates the plant applies a constant and a perturbation of x does not reach it;
    the gain K of the policy's unclipped output is then a gain the plant never applies. The
    clip's derivative passes no gradient to a saturated input (u or K)."""
    clipped = clip_control(system, u.reshape(-1, u.shape[-1])).reshape(u.shape)
    inside = (clipped == u).to(K.dtype)
    return clipped, K * inside[..., None]


def feedback_jacobian(
    policy: FeedbackFn, x: Tensor, x_ref: Tensor, u_ref: Tensor, t: Tensor
) -> Tensor:
    """K = ∂δu/∂x per sample with x*, u*, t held fixed: (N, m, n)."""

    def single(xi: Tensor, ri: Tensor, ui: Tensor, ti: Tensor) -> Tensor:
        return policy(*(a.unsqueeze(0) for a in (xi, ri, ui, ti))).squeeze(0)

    return vmap(jacrev(single))(x, x_ref, u_ref, t)


def closed_loop(
    system: ControlAffineSystem,
    x: Tensor,
    x_ref: Tensor,
    u_ref: Tensor,
    policy: FeedbackFn | None = None,
    t: Tensor | None = None,
) -> ClosedLoop:
    """Evaluate f, B, B⊥, their Jacobians and the controller at x: (N, n).

    ``policy`` None means δu = 0 (open loop, K = 0); t: (N, 1) is the policy's time input
    (zeros if None). The control is not clipped to U, so the conditions are those of the
    smooth closed loop.
    """
    f = system.f(x)
    B = system.B(x)
    df_dx = batched_jacobian(system.f, x)
    dB_dx = batched_jacobian(system.B, x)
    if policy is None:
        u = u_ref
        K = x.new_zeros(x.shape[0], system.m, system.n)
    else:
        t = x.new_zeros(x.shape[0], 1) if t is None else t
        u = u_ref + policy(x, x_ref, u_ref, t)
        K = feedback_jacobian(policy, x, x_ref, u_ref, t)
    return ClosedLoop(f, B, system.B_perp(x), df_dx, dB_dx, u, K)


def lie_derivatives(W_fn: MetricFn, x: Tensor, directions: Tensor) -> tuple[Tensor, Tensor]:
    """W(x) and ∂_v W = Σᵢ vᵢ ∂W/∂xᵢ for each of D direction fields.

    x: (N, n), directions: (D, N, n) → W: (N, n, n), ∂_v W: (D, N, n, n). One JVP per direction
    (vmapped); each row of the batch is independent, so a JVP of the batched function along a
    batched tangent gives every sample's directional derivative at once.
    """
    W = W_fn(x)

    def along(v: Tensor) -> Tensor:
        return jvp(W_fn, (x,), (v,))[1]

    return W, vmap(along)(directions)


def sym(A: Tensor) -> Tensor:
    """sym(A) = A + Aᵀ (the paper's definition, no ½)."""
    return A + A.transpose(-1, -2)


class Residuals(NamedTuple):
    """The CCM matrices at a batch of states."""

    W: Tensor
    """(N, n, n)."""
    M: Tensor
    """M = W⁻¹: (N, n, n)."""
    C_M: Tensor
    """Eq. (3): Ṁ + sym(M(A + BK)) + 2λM, (N, n, n); must be ≼ 0."""
    C_W1: Tensor
    """Eq. (4): B⊥ᵀ(−∂_f W + sym((∂f/∂x)W) + 2λW)B⊥, (N, n − m, n − m); must be ≺ 0."""
    C_W2: Tensor
    """Eq. (5): B⊥ᵀ(∂_{bⱼ}W − sym((∂bⱼ/∂x)W))B⊥, (N, m, n − m, n − m); must vanish."""


def ccm_residuals(W_fn: MetricFn, loop: ClosedLoop, x: Tensor, lam: float) -> Residuals:
    """C_M, C_W1 and C_W2ʲ of the metric ``W_fn`` around ``loop`` at x: (N, n).

    Ṁ = −M (∂_ẋ W) M along the closed-loop ẋ = f + Bu with the full control; by linearity of
    the JVP, ∂_ẋ W = ∂_f W + Σⱼ uⱼ ∂_{bⱼ}W, so m + 1 JVPs give every Lie derivative.
    """
    directions = torch.cat((loop.f.unsqueeze(0), loop.B.permute(2, 0, 1)), dim=0)
    W, dW = lie_derivatives(W_fn, x, directions)
    dW_f, dW_b = dW[0], dW[1:]
    dW_xdot = dW_f + torch.einsum("jnab,nj->nab", dW_b, loop.u)
    M = metric_inverse(W)
    M_dot = -M @ dW_xdot @ M
    C_M = M_dot + sym(M @ (loop.A + loop.B @ loop.K)) + 2 * lam * M

    Bp = loop.B_perp
    Bp_T = Bp.transpose(-1, -2)
    C_W1 = Bp_T @ (-dW_f + sym(loop.df_dx @ W) + 2 * lam * W) @ Bp
    dB_j = loop.dB_dx.permute(2, 0, 1, 3)  # (m, N, n, n): ∂bⱼ/∂x
    C_W2 = Bp_T.unsqueeze(0) @ (dW_b - sym(dB_j @ W.unsqueeze(0))) @ Bp.unsqueeze(0)
    return Residuals(W, M, C_M, C_W1, C_W2.transpose(0, 1))


class FeedbackTerms(NamedTuple):
    """C_M of Eq. (3) at fixed states, metric and model as an affine function of the control u
    and its gain K: C_M(u, K) = C₀ + Σⱼ uⱼGⱼ + sym(MBK) (Ṁ and A are linear in u)."""

    C0: Tensor
    """−M(∂_f W)M + sym(M ∂f/∂x) + 2λM: (N, n, n)."""
    G: Tensor
    """Gⱼ = −M(∂_{bⱼ}W)M + sym(M ∂bⱼ/∂x): (N, m, n, n)."""
    MB: Tensor
    """M B: (N, n, m)."""


def feedback_terms(W_fn: MetricFn, loop: ClosedLoop, x: Tensor, lam: float) -> FeedbackTerms:
    """The parts of C_M that do not depend on the controller, at x: (N, n); ``loop`` gives the
    model's f, B and Jacobians (its u and K are not used)."""
    directions = torch.cat((loop.f.unsqueeze(0), loop.B.permute(2, 0, 1)), dim=0)
    W, dW = lie_derivatives(W_fn, x, directions)
    M = metric_inverse(W)
    C0 = -M @ dW[0] @ M + sym(M @ loop.df_dx) + 2 * lam * M
    Mj = M.unsqueeze(1)
    dB_j = loop.dB_dx.permute(0, 2, 1, 3)  # (N, m, n, n): ∂bⱼ/∂x
    G = -Mj @ dW[1:].transpose(0, 1) @ Mj + sym(Mj @ dB_j)
    return FeedbackTerms(C0, G, M @ loop.B)


def feedback_C_M(terms: FeedbackTerms, u: Tensor, K: Tensor) -> Tensor:
    """C_M(u, K) from :func:`feedback_terms`; u: (..., N, m), K: (..., N, m, n), the terms'
    and the controller's leading dimensions (seeds, say) broadcast → (..., N, n, n)."""
    return terms.C0 + (u[..., None, None] * terms.G).sum(-3) + sym(terms.MB @ K)
