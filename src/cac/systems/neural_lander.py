"""NeuralLander (6D): a quadrotor's translational dynamics with learned-style aerodynamic residuals.

The original residual force F_a is a small pretrained network that cannot be shipped; SPEC §4
replaces it by a smooth least-squares surrogate over 12 features of (z, v), used here.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from cac.systems.base import ControlAffineSystem, SystemSpec

GRAVITY = 9.81

FA_FEATURES = (
    "1",
    "exp(-z/0.25)",
    "z",
    "v_x",
    "v_y",
    "v_z",
    "v_x^2",
    "v_y^2",
    "v_z^2",
    "v_x v_y",
    "v_x v_z",
    "v_y v_z",
)
"""Names of the features φₖ(z, v) of the F_a surrogate, in the order of ``FA_COEFFS``."""

FA_COEFFS = (
    (12.93, 1.64, 0.13),
    (-4.70, 0.33, 19.77),
    (-0.34, -0.28, 1.31),
    (-11.88, -0.80, -0.20),
    (0.50, -5.36, -0.15),
    (2.94, 0.45, 1.03),
    (-0.97, -0.21, 0.21),
    (0.35, -1.05, -0.72),
    (0.49, 0.01, 0.06),
    (-0.20, -0.04, 0.01),
    (-2.12, -0.67, -0.04),
    (-0.90, -0.88, -0.68),
)
"""Surrogate coefficients (c_x, c_y, c_z) in newtons, one row per feature (SPEC §4)."""

GROUND_EFFECT_LENGTH = 0.25
"""Decay length (m) of the ground-effect feature e^{−z/0.25}."""


@dataclass(frozen=True)
class NeuralLanderParams:
    mass: float = 1.47
    """m (kg)."""
    fa_gain: float = 1.0
    """Factor on the aerodynamic residual F_a (1 is the nominal surrogate)."""
    gravity: float = GRAVITY


NEURAL_LANDER_SPEC = SystemSpec(
    name="neurallander",
    state_names=("p_x", "p_y", "p_z", "v_x", "v_y", "v_z"),
    control_names=("a_x", "a_y", "a_z"),
    x_bounds=((-5.0, -5.0, 0.0, -1.0, -1.0, -1.0), (5.0, 5.0, 2.0, 1.0, 1.0, 1.0)),
    u_bounds=((-1.0, -1.0, -3.0), (1.0, 1.0, 9.0)),
    x0_bounds=((-3.0, -3.0, 0.5, 1.0, 0.0, 0.0), (3.0, 3.0, 1.0, 1.0, 0.0, 0.0)),
    xe_bounds=((-1.0, -1.0, -0.4, -1.0, -1.0, 0.0), (1.0, 1.0, 1.0, 1.0, 1.0, 0.0)),
    dt=0.03,
    horizon=3.0,
    position_idx=(0, 1, 2),
    # Replaced per reference by [0, 0, g] − F_a(x*₀)/m, see NeuralLander.reference_base.
    u_base=(0.0, 0.0, GRAVITY),
    ref_scale=(0.5, 0.5, 0.5),
    ref_column=(0, 1, 2),
)


def fa_features(z: Tensor, v: Tensor) -> Tensor:
    """Features φ(z, v) of the F_a surrogate. z: (N,), v: (N, 3) → (N, 12)."""
    vx, vy, vz = v.unbind(-1)
    return torch.stack(
        (
            torch.ones_like(z),
            torch.exp(-z / GROUND_EFFECT_LENGTH),
            z,
            vx,
            vy,
            vz,
            vx * vx,
            vy * vy,
            vz * vz,
            vx * vy,
            vx * vz,
            vy * vz,
        ),
        dim=-1,
    )


class NeuralLander(ControlAffineSystem):
    """x = [p, v] ∈ R⁶, u = commanded acceleration; ṗ = v, v̇ = F_a(z, v)/m − g e_z + u."""

    SPEC = NEURAL_LANDER_SPEC
    Params = NeuralLanderParams
    PX, PY, PZ, VX, VY, VZ = range(6)
    AX, AY, AZ = range(3)

    constant_B = torch.cat((torch.zeros(3, 3), torch.eye(3))).double()
    _COEFFS = torch.tensor(FA_COEFFS, dtype=torch.float64)

    def __init__(self, params: NeuralLanderParams | None = None) -> None:
        super().__init__(params)
        self._gravity = torch.tensor([0.0, 0.0, self.params.gravity], dtype=torch.float64)

    def aero_force(self, x: Tensor) -> Tensor:
        """Residual aerodynamic force F_a(z, v) in newtons. x: (N, 6) → (N, 3)."""
        phi = fa_features(x[:, self.PZ], x[:, self.VX : self.VZ + 1])
        return self.params.fa_gain * (phi @ self._COEFFS.to(x))

    def f(self, x: Tensor) -> Tensor:
        accel = self.aero_force(x) / self.params.mass - self._gravity.to(x)
        return torch.cat((x[:, self.VX : self.VZ + 1], accel), dim=-1)

    def reference_base(self, x_ref0: Tensor) -> Tensor:
        """u_base = [0, 0, g] − F_a(x*₀)/m, F_a evaluated once at the reference's start."""
        return self._gravity.to(x_ref0) - self.aero_force(x_ref0) / self.params.mass
