"""LQR tracking on the learned model (SPEC §9): linearise at (x*ₖ, u*ₖ), solve, δu = −K e.

The controller returns δu only; the simulator adds u* once (fault §12.3 avoided). Where the
Riccati equation has no stabilising solution at some reference point, the last gain of that
environment is used (zero before any) and the event is counted in ``fallbacks``, so that it
shows in the evaluation instead of passing silently.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from torch.func import jacrev, vmap

from cac.control.riccati import RiccatiError, lqr_gain, lqr_gains
from cac.sim.references import ReferenceBank
from cac.sim.tracking import Observation
from cac.systems.base import ControlAffineSystem


@dataclass(frozen=True)
class LQRConfig:
    """Weights Q = q·I and R = r·I."""

    q: float = 1.0
    """State weight: Q = q·I."""
    r: float = 1.0
    """Control weight: R = r·I."""

    def __post_init__(self) -> None:
        if not self.q > 0 or not self.r > 0:
            raise ValueError(f"lqr.q and lqr.r must be positive, got {self.q}, {self.r}")


def linearise(model: ControlAffineSystem, x_ref: Tensor, u_ref: Tensor) -> tuple[Tensor, Tensor]:
    """A = ∂(f + Bu*)/∂x at x*, B = B(x*): (N, n, n), (N, n, m), by vmap(jacrev)."""

    def single(xi: Tensor, ui: Tensor) -> Tensor:
        return model.xdot(xi.unsqueeze(0), ui.unsqueeze(0)).squeeze(0)

    with torch.no_grad():
        A = vmap(jacrev(single))(x_ref, u_ref)
        B = model.B(x_ref)
    return A, B


class LQRGains:
    """Gains for a batch of linearisations, with the fallback rule."""

    def __init__(self, config: LQRConfig, n: int, m: int) -> None:
        self.Q, self.R = config.q * np.eye(n), config.r * np.eye(m)
        self.n, self.m = n, m
        self.fallbacks = 0
        self.solves = 0

    def solve(self, A: Tensor, B: Tensor, previous: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """K: (N, m, n) for A: (N, n, n), B: (N, n, m), and the (N,) mask of failed solves.

        All N CAREs are solved at once (:func:`~cac.control.riccati.lqr_gains`); a pair that
        solve does not certify is retried with scipy's Schur solver alone, and one that fails
        there too keeps ``previous`` (zero if None) and is counted in ``fallbacks``.
        """
        K, _, ok = lqr_gains(A, B, torch.from_numpy(self.Q), torch.from_numpy(self.R))
        if previous is not None:
            K = torch.where(ok[:, None, None], K, previous.double())
        else:
            K = torch.where(ok[:, None, None], K, torch.zeros_like(K))
        failed = ~ok
        for i in failed.nonzero().flatten().tolist():
            try:
                gain = lqr_gain(A[i].double().numpy(), B[i].double().numpy(), self.Q, self.R)[0]
            except RiccatiError:
                continue
            K[i], failed[i] = torch.from_numpy(gain), False
        self.solves += A.shape[0]
        self.fallbacks += int(failed.sum())
        return K, failed


class RiccatiController:
    """δu = −K e with K from a CARE solved every step; subclasses give the pair (A, B).

    :meth:`linearisation` returns the pairs of P distinct points and ``which`` (N,) mapping each
    environment to its point, so environments that share a point share its solve. A failed
    solve keeps that environment's previous gain (zero before any) and is counted.
    """

    def __init__(self, model: ControlAffineSystem, config: LQRConfig | None = None) -> None:
        self.model = model
        self.gains = LQRGains(config or LQRConfig(), model.n, model.m)
        self._last: Tensor | None = None

    @property
    def fallbacks(self) -> int:
        return self.gains.fallbacks

    def diagnostics(self) -> dict[str, int]:
        """Riccati solves without a stabilising solution so far (kept visible in summaries)."""
        return {"riccati_fallbacks": self.fallbacks}

    def linearisation(self, obs: Observation) -> tuple[Tensor, Tensor, Tensor]:
        """A: (P, n, n), B: (P, n, m) and which: (N,) long."""
        raise NotImplementedError

    def __call__(self, obs: Observation) -> Tensor:
        A, B, which = self.linearisation(obs)
        K_points, failed = self.gains.solve(A, B)
        K = K_points[which]
        if self._last is not None and self._last.shape == K.shape:
            K = torch.where(failed[which][:, None, None], self._last, K)
        self._last = K
        e = self.model.state_error(obs.x, obs.x_ref).double()
        return -torch.einsum("nij,nj->ni", K, e).to(obs.x.dtype)


class LQRController(RiccatiController):
    """Online LQR: every step, linearise the model at each (x*ₖ, u*ₖ) and solve the CARE."""

    def linearisation(self, obs: Observation) -> tuple[Tensor, Tensor, Tensor]:
        # Environments that follow the same reference share (x*ₖ, u*ₖ): solve each point once.
        points, which = torch.unique(
            torch.cat((obs.x_ref, obs.u_ref), dim=-1), dim=0, return_inverse=True
        )
        n = self.model.n
        A, B = linearise(self.model, points[:, :n].float(), points[:, n:].float())
        return A, B, which


def gain_schedule(
    model: ControlAffineSystem, references: ReferenceBank, config: LQRConfig | None = None
) -> tuple[Tensor, int]:
    """Gains K[r, k]: (R, L, m, n) along every reference of a bank, in one pass.

    Gains depend on the reference only, so they can be computed once at reset. Returns the
    schedule and the number of points where the solve failed (filled from the previous step).
    """
    R, L = references.u.shape[:2]
    x_ref = references.x[:, :L].reshape(R * L, -1)
    u_ref = references.u.reshape(R * L, -1)
    A, B = linearise(model, x_ref.float(), u_ref.float())
    gains = LQRGains(config or LQRConfig(), model.n, model.m)
    K, failed = gains.solve(A, B)
    K, failed = K.reshape(R, L, model.m, model.n), failed.reshape(R, L)
    for k in range(1, L):  # a failed point keeps the gain of the step before it
        K[failed[:, k], k] = K[failed[:, k], k - 1]
    return K, int(failed.sum())
