"""PVTOL (6D): planar vertical take-off and landing aircraft with body-frame velocities."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from cac.systems.base import ControlAffineSystem, SystemSpec

GRAVITY = 9.81
_MASS, _INERTIA, _ARM = 0.486, 0.00383, 0.25
_HOVER = _MASS * GRAVITY / 2  # thrust per rotor that balances gravity at the nominal mass


@dataclass(frozen=True)
class PVTOLParams:
    mass: float = _MASS
    """m (kg)."""
    inertia: float = _INERTIA
    """J (kg m²)."""
    arm: float = _ARM
    """l, rotor distance from the centre (m)."""
    gravity: float = GRAVITY


PVTOL_SPEC = SystemSpec(
    name="pvtol",
    state_names=("p_x", "p_z", "phi", "v_x", "v_z", "phi_dot"),
    control_names=("u_1", "u_2"),
    x_bounds=(
        (-3.0, 0.0, -math.pi / 3, -2.0, -1.0, -math.pi / 3),
        (3.0, 6.0, math.pi / 3, 2.0, 1.0, math.pi / 3),
    ),
    # Actuator limits are physical: they stay at the nominal hover thrust ± 1 under mismatch.
    u_bounds=((_HOVER - 1.0, _HOVER - 1.0), (_HOVER + 1.0, _HOVER + 1.0)),
    x0_bounds=((-1.0, 1.0, -0.1, 0.5, 0.0, 0.0), (1.0, 2.0, 0.1, 1.0, 0.0, 0.0)),
    xe_bounds=((-0.5,) * 6, (0.5,) * 6),
    dt=0.03,
    horizon=6.0,
    position_idx=(0, 1),
    u_base=(_HOVER, _HOVER),
    ref_scale=(0.1, 0.1),
    ref_column=(0, 0),
)


class PVTOL(ControlAffineSystem):
    """x = [p_x, p_z, φ, v_x, v_z, φ̇], u = [u₁, u₂] (rotor thrusts); SPEC §4."""

    SPEC = PVTOL_SPEC
    Params = PVTOLParams
    PX, PZ, PHI, VX, VZ, PHI_DOT = range(6)
    U1, U2 = range(2)

    def f(self, x: Tensor) -> Tensor:
        g = self.params.gravity
        phi, vx, vz, dphi = x[:, self.PHI], x[:, self.VX], x[:, self.VZ], x[:, self.PHI_DOT]
        c, s = torch.cos(phi), torch.sin(phi)
        return torch.stack(
            (
                vx * c - vz * s,
                vx * s + vz * c,
                dphi,
                vz * dphi - g * s,
                -vx * dphi - g * c,
                torch.zeros_like(phi),
            ),
            dim=-1,
        )

    def __init__(self, params: PVTOLParams | None = None) -> None:
        super().__init__(params)
        inv_m, lever = 1.0 / self.params.mass, self.params.arm / self.params.inertia
        self.constant_B = torch.tensor(
            [[0.0, 0.0]] * 4 + [[inv_m, inv_m], [lever, -lever]], dtype=torch.float64
        )
