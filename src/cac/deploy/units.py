"""Physical units of each system's state and control coordinates (SPEC §4), for deployment."""

from __future__ import annotations

from cac.systems import ControlAffineSystem

UNITS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "car": (("m", "m", "rad", "m/s"), ("rad/s", "m/s^2")),
    "pvtol": (("m", "m", "rad", "m/s", "m/s", "rad/s"), ("N", "N")),
    "neurallander": (("m", "m", "m", "m/s", "m/s", "m/s"), ("m/s^2", "m/s^2", "m/s^2")),
    "quadrotor": (
        ("m", "m", "m", "m/s", "m/s", "m/s", "m/s^2", "rad", "rad", "rad"),
        ("m/s^3", "rad/s", "rad/s", "rad/s"),
    ),
    "turtlebot": (("m", "m", "rad"), ("m/s", "rad/s")),
}
"""System → (state units, control units), in the order of the spec's names."""


def units_of(system: ControlAffineSystem) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(state units, control units) of ``system``: :data:`UNITS` for the paper's systems, else
    the spec's ``state_units`` / ``control_units``, with ``""`` where a unit is not given."""
    if system.name in UNITS:
        return UNITS[system.name]
    spec = system.spec
    return spec.state_units or ("",) * spec.n, spec.control_units or ("",) * spec.m
