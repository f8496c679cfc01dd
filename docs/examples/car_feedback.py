"""Your own controller: a hand-written tracking law for the Car (docs/own-controller.md)."""

from __future__ import annotations

import torch
from torch import Tensor

from cac.sim.tracking import Observation
from cac.systems import Car, ControlAffineSystem


class CarFeedback:
    """δu = (δω, δa) from the along-track, cross-track, heading and speed errors.

    The position error is rotated into the reference's frame (heading θ*), so that the gains
    mean the same thing whichever way the reference points.
    """

    def __init__(
        self,
        system: ControlAffineSystem,
        k_long: float = 1.0,
        k_lat: float = 2.0,
        k_theta: float = 2.0,
        k_v: float = 1.0,
    ) -> None:
        if system.name != "car":
            raise ValueError(f"CarFeedback controls the car, not {system.name!r}")
        self.system = system
        self.k_long, self.k_lat, self.k_theta, self.k_v = k_long, k_lat, k_theta, k_v

    def __call__(self, obs: Observation) -> Tensor:
        """δu: (N, 2) for a batch of observations (x, x*, u*, t)."""
        e = self.system.state_error(obs.x, obs.x_ref)  # δx = x − x*: (N, 4)
        theta_ref = obs.x_ref[:, Car.THETA]
        c, s = torch.cos(theta_ref), torch.sin(theta_ref)
        e_long = c * e[:, Car.PX] + s * e[:, Car.PY]
        e_lat = -s * e[:, Car.PX] + c * e[:, Car.PY]
        d_omega = -self.k_lat * e_lat - self.k_theta * e[:, Car.THETA]
        d_a = -self.k_long * e_long - self.k_v * e[:, Car.V]
        return torch.stack((d_omega, d_a), dim=-1)


def make(system: ControlAffineSystem) -> CarFeedback:
    """A controller factory: it gets the system and returns a Controller."""
    return CarFeedback(system)
