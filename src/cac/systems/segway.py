"""Segway (4D): regulation of a two-wheeled inverted pendulum to upright rest (SPEC §13.4).

Written through the public extension API alone (a :class:`SystemSpec` and batched f, B), as a
user's own robot would be. The coefficients are those of the authors' later code, an identified
model whose constants are not separated into physical parameters.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from cac.systems.base import ControlAffineSystem, SystemSpec

SEGWAY_SPEC = SystemSpec(
    name="segway",
    state_names=("p", "theta", "v", "omega"),
    control_names=("u",),
    x_bounds=((-5.0, -math.pi / 3, -1.0, -math.pi), (5.0, math.pi / 3, 1.0, math.pi)),
    u_bounds=((-3.0,), (3.0,)),
    # Regulation: the reference is the upright rest x* ≡ 0 under u* ≡ 0 (f(0) = 0).
    x0_bounds=((0.0,) * 4, (0.0,) * 4),
    xe_bounds=((-1.0, -math.pi / 3, -0.5, -math.pi), (1.0, math.pi / 3, 0.5, math.pi)),
    dt=0.03,
    horizon=6.0,
    position_idx=(0,),
    u_base=(0.0,),
    ref_scale=(0.0,),
    ref_column=(0,),
    state_units=("m", "rad", "m/s", "rad/s"),
)


class Segway(ControlAffineSystem):
    """x = [p, θ, v, ω], u ∈ R; ṗ = v, θ̇ = ω, and with c = cos θ, s = sin θ:

    v̇ = (c (9.8 s + 11.5 v) + 68.4 v − 1.2 ω² s + (−1.8 c − 10.9) u) / (c − 24.7),
    ω̇ = (−58.8 v c − 243.5 v − s (208.3 + ω² c) + (9.3 c + 38.6) u) / (c² − 24.7).
    """

    SPEC = SEGWAY_SPEC
    P, THETA, V, OMEGA = range(4)
    U = 0

    def f(self, x: Tensor) -> Tensor:
        theta, v, omega = x[:, self.THETA], x[:, self.V], x[:, self.OMEGA]
        c, s = torch.cos(theta), torch.sin(theta)
        v_dot = (c * (9.8 * s + 11.5 * v) + 68.4 * v - 1.2 * omega**2 * s) / (c - 24.7)
        omega_dot = (-58.8 * v * c - 243.5 * v - s * (208.3 + omega**2 * c)) / (c**2 - 24.7)
        return torch.stack((v, omega, v_dot, omega_dot), dim=-1)

    def B(self, x: Tensor) -> Tensor:
        c = torch.cos(x[:, self.THETA])
        zero = torch.zeros_like(c)
        column = (zero, zero, (-1.8 * c - 10.9) / (c - 24.7), (9.3 * c + 38.6) / (c**2 - 24.7))
        return torch.stack(column, dim=-1).unsqueeze(-1)
