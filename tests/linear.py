"""A linear test system ẋ = A x + B u with known matrices."""

from dataclasses import dataclass

import torch

from cac.systems.base import ControlAffineSystem, SystemSpec

LINEAR_SPEC = SystemSpec(
    name="linear",
    state_names=("p", "v"),
    control_names=("a",),
    x_bounds=((-50.0, -50.0), (50.0, 50.0)),
    u_bounds=((-2.0,), (2.0,)),
    x0_bounds=((-1.0, -1.0), (1.0, 1.0)),
    xe_bounds=((-1.0, -1.0), (1.0, 1.0)),
    dt=0.05,
    horizon=2.0,
    position_idx=(0,),
    u_base=(0.0,),
    ref_scale=(1.0,),
    ref_column=(0,),
)


@dataclass(frozen=True)
class LinearParams:
    pass


class Linear(ControlAffineSystem):
    """ẋ = A x + B u with A = [[0, 1], [−1, −0.5]], B = [0, 1]ᵀ."""

    SPEC = LINEAR_SPEC
    Params = LinearParams
    constant_B = torch.tensor([[0.0], [1.0]], dtype=torch.float64)

    A = torch.tensor([[0.0, 1.0], [-1.0, -0.5]], dtype=torch.float64)

    def f(self, x):
        return x @ self.A.to(x).T
