"""The tracking systems, their base class and their registry.

The five systems of the paper and the Segway and CartPole of SPEC §13.4, the last two written
through the same extension API as a user's own robot (:class:`ControlAffineSystem`,
:func:`register_system`, ``make_system("module:Class")``).

>>> from cac.systems import make_system
>>> car = make_system("car")
>>> car.n, car.m, car.dt
(4, 2, 0.03)
"""

from __future__ import annotations

from cac.systems.base import ControlAffineSystem, NoParams, SystemSpec, null_space_basis
from cac.systems.car import Car
from cac.systems.cartpole import CartPole
from cac.systems.neural_lander import NeuralLander
from cac.systems.pvtol import PVTOL
from cac.systems.quadrotor import Quadrotor
from cac.systems.registry import (
    available_systems,
    check_system,
    make_system,
    register_system,
    system_class,
    system_name,
)
from cac.systems.segway import Segway
from cac.systems.turtlebot import TurtleBot

for _cls in (Car, PVTOL, NeuralLander, Quadrotor, TurtleBot, Segway, CartPole):
    register_system(_cls)

__all__ = [
    "PVTOL",
    "Car",
    "CartPole",
    "ControlAffineSystem",
    "NeuralLander",
    "NoParams",
    "Quadrotor",
    "Segway",
    "SystemSpec",
    "TurtleBot",
    "available_systems",
    "check_system",
    "make_system",
    "null_space_basis",
    "register_system",
    "system_class",
    "system_name",
]
