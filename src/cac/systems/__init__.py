"""The five tracking systems and their registry.

>>> from cac.systems import make_system
>>> car = make_system("car")
>>> car.n, car.m, car.dt
(4, 2, 0.03)
"""

from __future__ import annotations

from cac.systems.base import ControlAffineSystem, SystemSpec, null_space_basis
from cac.systems.car import Car
from cac.systems.neural_lander import NeuralLander
from cac.systems.pvtol import PVTOL
from cac.systems.quadrotor import Quadrotor
from cac.systems.turtlebot import TurtleBot

_REGISTRY: dict[str, type[ControlAffineSystem]] = {
    cls.SPEC.name: cls for cls in (Car, PVTOL, NeuralLander, Quadrotor, TurtleBot)
}


def available_systems() -> list[str]:
    """Registry names of the systems, in the paper's order."""
    return list(_REGISTRY)


def make_system(name: str, **params: float) -> ControlAffineSystem:
    """The system called ``name`` with its nominal constants, or with some replaced.

    >>> make_system("pvtol", mass=0.5).params.mass
    0.5
    """
    key = name.strip().lower().replace("-", "").replace("_", "")
    aliases = {"turtlebot3": "turtlebot"}
    key = aliases.get(key, key)
    if key not in _REGISTRY:
        raise ValueError(f"unknown system {name!r}; choose one of: {', '.join(_REGISTRY)}")
    system = _REGISTRY[key]()
    return system.with_params(**params) if params else system


__all__ = [
    "PVTOL",
    "Car",
    "ControlAffineSystem",
    "NeuralLander",
    "Quadrotor",
    "SystemSpec",
    "TurtleBot",
    "available_systems",
    "make_system",
    "null_space_basis",
]
