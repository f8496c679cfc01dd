"""CartPole (4D): regulation of a pole on a cart to θ = 0 (SPEC §13.4).

Written through the public extension API alone (a :class:`SystemSpec`, ``Params`` and batched
f, B), as a user's own robot would be.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from cac.systems.base import ControlAffineSystem, SystemSpec


@dataclass(frozen=True)
class CartPoleParams:
    cart_mass: float = 1.0
    """m_c (kg)."""
    pole_mass: float = 1.0
    """m_p (kg)."""
    length: float = 1.0
    """l (m)."""
    gravity: float = 9.81
    """g (m/s²)."""


CARTPOLE_SPEC = SystemSpec(
    name="cartpole",
    state_names=("p", "theta", "v", "omega"),
    control_names=("force",),
    x_bounds=((-5.0, -math.pi / 3, -1.0, -1.0), (5.0, math.pi / 3, 1.0, 1.0)),
    u_bounds=((-3.0,), (3.0,)),
    # Regulation: the reference is the rest state x* ≡ 0 under u* ≡ 0 (f(0) = 0).
    x0_bounds=((0.0,) * 4, (0.0,) * 4),
    xe_bounds=((-0.3,) * 4, (0.3,) * 4),
    dt=0.03,
    horizon=10.0,
    position_idx=(0,),
    u_base=(0.0,),
    ref_scale=(0.0,),
    ref_column=(0,),
    state_units=("m", "rad", "m/s", "rad/s"),
    control_units=("N",),
)


class CartPole(ControlAffineSystem):
    """x = [p, θ, v, ω], u = force on the cart; with D = m_c + m_p sin²θ:

    ṗ = v, θ̇ = ω, v̇ = (m_p sin θ (l ω² − g cos θ) + u) / D,
    ω̇ = (m_p l ω² cos θ sin θ − (m_c + m_p) g sin θ + u cos θ) / (l D).
    """

    SPEC = CARTPOLE_SPEC
    Params = CartPoleParams
    P, THETA, V, OMEGA = range(4)
    FORCE = 0

    def _trig(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(cos θ, sin θ, D): (N,) each."""
        theta = x[:, self.THETA]
        c, s = torch.cos(theta), torch.sin(theta)
        return c, s, self.params.cart_mass + self.params.pole_mass * s**2

    def f(self, x: Tensor) -> Tensor:
        p = self.params
        c, s, d = self._trig(x)
        v, omega = x[:, self.V], x[:, self.OMEGA]
        v_dot = p.pole_mass * s * (p.length * omega**2 - p.gravity * c) / d
        omega_dot = (
            p.pole_mass * p.length * omega**2 * c * s - (p.cart_mass + p.pole_mass) * p.gravity * s
        ) / (p.length * d)
        return torch.stack((v, omega, v_dot, omega_dot), dim=-1)

    def B(self, x: Tensor) -> Tensor:
        c, _, d = self._trig(x)
        zero = torch.zeros_like(c)
        column = (zero, zero, 1 / d, c / (self.params.length * d))
        return torch.stack(column, dim=-1).unsqueeze(-1)
