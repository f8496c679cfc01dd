"""Batched Jacobians of batched functions by ``torch.func`` (no loop over the batch or entries)."""

from __future__ import annotations

from collections.abc import Callable

from torch import Tensor
from torch.func import jacrev, vmap


def batched_jacobian(fn: Callable[[Tensor], Tensor], x: Tensor) -> Tensor:
    """∂fn/∂x per sample for a batched ``fn``: (N, n) → (N, *out).

    Returns (N, *out, n); e.g. for f: ∂f/∂x (N, n, n), for B: ∂B/∂x (N, n, m, n), whose
    [..., j, :] slice is ∂bⱼ/∂x.
    """

    def single(xi: Tensor) -> Tensor:
        return fn(xi.unsqueeze(0)).squeeze(0)

    return vmap(jacrev(single))(x)
