"""Your own robot in one file: a hovercraft with a body-fixed thruster (docs/own-robot.md)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from cac.systems.base import ControlAffineSystem, SystemSpec


@dataclass(frozen=True)
class HovercraftParams:
    """Physical constants, which model-mismatch studies scale: ``with_params(mass=2.0)``."""

    mass: float = 1.0
    """m (kg)."""
    drag: float = 0.5
    """Linear drag c (1/s)."""


class Hovercraft(ControlAffineSystem):
    """x = [p_x, p_y, θ, v_x, v_y], u = [ω, F]: turn rate and the thrust along the heading.

    f(x) = [v_x, v_y, 0, −c·v_x, −c·v_y],  B(x) = [0 0; 0 0; 1 0; 0 cosθ/m; 0 sinθ/m].
    """

    SPEC = SystemSpec(
        name="hovercraft",
        state_names=("p_x", "p_y", "theta", "v_x", "v_y"),
        control_names=("omega", "F"),
        x_bounds=((-5.0, -5.0, -3.2, -2.0, -2.0), (5.0, 5.0, 3.2, 2.0, 2.0)),
        u_bounds=((-2.0, -2.0), (2.0, 2.0)),
        x0_bounds=((-1.0, -1.0, -1.0, 0.0, 0.0), (1.0, 1.0, 1.0, 0.0, 0.0)),
        xe_bounds=((-0.5, -0.5, -0.3, -0.2, -0.2), (0.5, 0.5, 0.3, 0.2, 0.2)),
        dt=0.05,
        horizon=5.0,
        position_idx=(0, 1),  # reaching the bound of p_x or p_y ends an episode
        u_base=(0.0, 0.5),  # reference controls: u_base + sinusoids ...
        ref_scale=(1.0, 0.5),  # ... scaled by c ...
        ref_column=(0, 1),  # ... with their own weights for each control
    )
    Params = HovercraftParams
    PX, PY, THETA, VX, VY = range(5)
    OMEGA, F = range(2)

    def f(self, x: Tensor) -> Tensor:
        """Drift f(x). x: (N, 5) → (N, 5)."""
        v = x[:, self.VX : self.VY + 1]
        return torch.cat((v, torch.zeros_like(x[:, :1]), -self.params.drag * v), dim=-1)

    def B(self, x: Tensor) -> Tensor:
        """Actuation matrix B(x). x: (N, 5) → (N, 5, 2), one column per control."""
        theta = x[:, self.THETA]
        zero, one = torch.zeros_like(theta), torch.ones_like(theta)
        turn = torch.stack((zero, zero, one, zero, zero), dim=-1)
        heading = (zero, zero, zero, torch.cos(theta), torch.sin(theta))
        thrust = torch.stack(heading, dim=-1) / self.params.mass
        return torch.stack((turn, thrust), dim=-1)
