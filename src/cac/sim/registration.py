"""Gymnasium ids of the tracking tasks; registering needs gymnasium alone, not the simulator."""

from __future__ import annotations

GYM_IDS = {
    "car": "cac/Car-v0",
    "pvtol": "cac/PVTOL-v0",
    "neurallander": "cac/NeuralLander-v0",
    "quadrotor": "cac/Quadrotor-v0",
    "turtlebot": "cac/TurtleBot3-v0",
    "segway": "cac/Segway-v0",
    "cartpole": "cac/CartPole-v0",
}
"""System name → gymnasium id."""


def register_envs() -> None:
    """Register every task with gymnasium (idempotent)."""
    from gymnasium.envs.registration import register, registry

    for system, env_id in GYM_IDS.items():
        if env_id not in registry:
            register(
                id=env_id,
                entry_point="cac.sim.gym_env:TrackingGymEnv",
                vector_entry_point="cac.sim.gym_env:TrackingVectorEnv",
                kwargs={"system": system},
            )
