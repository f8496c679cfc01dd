"""Quadrotor (10D): thrust and attitude-rate controlled quadrotor, z pointing down."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from cac.systems.base import ControlAffineSystem, SystemSpec

GRAVITY = 9.81
_ANGLE = math.pi / 3


@dataclass(frozen=True)
class QuadrotorParams:
    gravity: float = GRAVITY


QUADROTOR_SPEC = SystemSpec(
    name="quadrotor",
    state_names=("p_x", "p_y", "p_z", "v_x", "v_y", "v_z", "f_T", "theta_x", "theta_y", "theta_z"),
    control_names=("f_T_dot", "theta_x_dot", "theta_y_dot", "theta_z_dot"),
    x_bounds=(
        (-30.0, -30.0, -30.0, -1.5, -1.5, -1.5, 0.5 * GRAVITY, -_ANGLE, -_ANGLE, -_ANGLE),
        (30.0, 30.0, 30.0, 1.5, 1.5, 1.5, 2.0 * GRAVITY, _ANGLE, _ANGLE, _ANGLE),
    ),
    u_bounds=((-1.0,) * 4, (1.0,) * 4),
    x0_bounds=(
        (-5.0, -5.0, -5.0, -1.0, -1.0, -1.0, GRAVITY, 0.0, 0.0, 0.0),
        (5.0, 5.0, 5.0, 1.0, 1.0, 1.0, GRAVITY, 0.0, 0.0, 0.0),
    ),
    xe_bounds=((-0.5,) * 10, (0.5,) * 10),
    dt=0.03,
    horizon=6.0,
    position_idx=(0, 1, 2),
    u_base=(0.0,) * 4,
    ref_scale=(2.0,) * 4,
    ref_column=(0, 0, 0, 0),
)


class Quadrotor(ControlAffineSystem):
    """x = [p, v, f_T, θ_x, θ_y, θ_z], u = [ḟ_T, θ̇]; v̇ = g e_z − f_T R(θ) e_z (SPEC §4)."""

    SPEC = QUADROTOR_SPEC
    Params = QuadrotorParams
    PX, PY, PZ, VX, VY, VZ, THRUST, THETA_X, THETA_Y, THETA_Z = range(10)
    THRUST_RATE, ROLL_RATE, PITCH_RATE, YAW_RATE = range(4)

    constant_B = torch.cat((torch.zeros(6, 4), torch.eye(4))).double()

    def f(self, x: Tensor) -> Tensor:
        thrust, tx, ty = x[:, self.THRUST], x[:, self.THETA_X], x[:, self.THETA_Y]
        cy = torch.cos(ty)
        accel = torch.stack(
            (
                -thrust * torch.sin(ty),
                thrust * cy * torch.sin(tx),
                self.params.gravity - thrust * cy * torch.cos(tx),
            ),
            dim=-1,
        )
        return torch.cat((x[:, self.VX : self.VZ + 1], accel, torch.zeros_like(x[:, 6:])), dim=-1)
