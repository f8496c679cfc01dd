"""The one step rule shared by the simulator and the reference generator (SPEC §2)."""

from __future__ import annotations

import torch
from torch import Tensor

from cac.systems.base import ControlAffineSystem


def clip_control(system: ControlAffineSystem, u: Tensor) -> Tensor:
    """clip_U(u). u: (N, m) → (N, m)."""
    b = system.bounds(u)
    return torch.clamp(u, b.u_min, b.u_max)


def euler_step(system: ControlAffineSystem, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
    """Advance x: (N, n) one step under the already clipped control u: (N, m).

    Returns ``(x_next, terminated)``: the Euler step x + dt·(f(x) + B(x)u), terminated (N,) where
    a position coordinate reached its bound, and x_next clipped to X (wrapped angles wrapped),
    in this order.
    """
    b = system.bounds(x)
    x_next = x + system.dt * system.xdot(x, u)
    terminated = ((x_next <= b.position_lower) | (x_next >= b.position_upper)).any(dim=-1)
    x_next = torch.clamp(system.wrap(x_next), b.x_min, b.x_max)
    return x_next, terminated
