"""TurtleBot3 Burger (3D): a unicycle with friction factors identified on the real robot."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from cac.systems.base import ControlAffineSystem, SystemSpec


@dataclass(frozen=True)
class TurtleBotParams:
    c1: float = 0.9061
    """Gain of v on ṗ_x (least squares on the real robot)."""
    c2: float = 0.8831
    """Gain of v on ṗ_y."""
    c3: float = 0.8548
    """Gain of ω on θ̇."""


TURTLEBOT_SPEC = SystemSpec(
    name="turtlebot",
    state_names=("p_x", "p_y", "theta"),
    control_names=("v", "omega"),
    x_bounds=((-5.0, -2.0, 0.0), (0.0, 2.0, 2 * math.pi)),
    u_bounds=((0.0, -1.82), (0.22, 1.82)),
    x0_bounds=((-1.7, 0.75, math.pi), (-1.3, 1.15, 1.5 * math.pi)),
    xe_bounds=((-0.1, -0.1, -0.25 * math.pi), (0.1, 0.1, 0.25 * math.pi)),
    dt=0.1,
    horizon=20.0,
    position_idx=(0, 1),
    wrapped_idx=(2,),
    # Our choice (SPEC leaves it open): the forward speed varies by a few cm/s around 0.11 m/s
    # and the turn rate by about ±0.5 rad/s, so references stay inside the mocap area for 20 s.
    u_base=(0.11, 0.0),
    ref_scale=(0.04, 0.5),
    ref_column=(0, 1),
    driftless=True,
)


class TurtleBot(ControlAffineSystem):
    """x = [p_x, p_y, θ], u = [v, ω]; f = 0, B = [[c₁cosθ, 0], [c₂sinθ, 0], [0, c₃]]."""

    SPEC = TURTLEBOT_SPEC
    Params = TurtleBotParams
    PX, PY, THETA = range(3)
    V, OMEGA = range(2)

    def f(self, x: Tensor) -> Tensor:
        return torch.zeros_like(x)

    def B(self, x: Tensor) -> Tensor:
        p = self.params
        theta = x[:, self.THETA]
        zero = torch.zeros_like(theta)
        rows = (
            torch.stack((p.c1 * torch.cos(theta), zero), dim=-1),
            torch.stack((p.c2 * torch.sin(theta), zero), dim=-1),
            torch.stack((zero, zero + p.c3), dim=-1),
        )
        return torch.stack(rows, dim=-2)
