"""Car (4D): a Dubins car with acceleration input (paper §B.3, SPEC §4)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from cac.systems.base import ControlAffineSystem, SystemSpec


@dataclass(frozen=True)
class CarParams:
    """The car has no physical constants: its model is pure kinematics."""


CAR_SPEC = SystemSpec(
    name="car",
    state_names=("p_x", "p_y", "theta", "v"),
    control_names=("omega", "a"),
    x_bounds=((-5.0, -5.0, -math.pi, 1.0), (5.0, 5.0, math.pi, 2.0)),
    u_bounds=((-3.0, -3.0), (3.0, 3.0)),
    x0_bounds=((-2.0, -2.0, -1.0, 1.5), (2.0, 2.0, 1.0, 1.5)),
    xe_bounds=((-1.0, -1.0, -1.0, -1.0), (1.0, 1.0, 1.0, 1.0)),
    dt=0.03,
    horizon=6.0,
    position_idx=(0, 1),
    u_base=(0.0, 0.0),
    # Only the turn rate is sinusoidal; the reference acceleration a* is identically zero.
    ref_scale=(1.0, 0.0),
    ref_column=(0, 1),
)


class Car(ControlAffineSystem):
    """x = [p_x, p_y, θ, v], u = [ω, a]; f = [v cosθ, v sinθ, 0, 0], B = [0; 0; e₁ᵀ; e₂ᵀ]."""

    SPEC = CAR_SPEC
    Params = CarParams
    PX, PY, THETA, V = range(4)
    OMEGA, ACC = range(2)

    constant_B = torch.tensor([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)

    def f(self, x: Tensor) -> Tensor:
        theta, v = x[:, self.THETA], x[:, self.V]
        zero = torch.zeros_like(v)
        return torch.stack((v * torch.cos(theta), v * torch.sin(theta), zero, zero), dim=-1)
