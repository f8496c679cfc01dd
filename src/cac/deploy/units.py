"""Physical units of each system's state and control coordinates (SPEC §4), for deployment."""

from __future__ import annotations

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
