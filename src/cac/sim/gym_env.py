"""Gymnasium adapters: one tracking task as ``gymnasium.Env`` and N of them as a ``VectorEnv``.

Observations are a ``Dict`` of the named fields (x, x_ref, u_ref, t) at the same step index;
actions are δu, and the environment applies u = clip_U(u* + δu). Registered ids:
``cac/Car-v0``, ``cac/PVTOL-v0``, ``cac/NeuralLander-v0``, ``cac/Quadrotor-v0``,
``cac/TurtleBot3-v0``, ``cac/Segway-v0``, ``cac/CartPole-v0`` (available after ``import cac``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from cac.sim.tracking import MAX_SEED, Observation, TrackingEnv
from cac.systems import ControlAffineSystem, make_system


def observation_space(system: ControlAffineSystem) -> spaces.Dict:
    """Dict space of one observation.

    x lies in X after the first step, but x₀ = x*₀ + xₑ₀ is not clipped, so its box also
    covers X₀ + Xₑ (wrapped angles stay in [0, 2π]).
    """
    n, m = system.n, system.m
    lo = torch.minimum(system.x_min, system.x0_min + system.xe_min)
    hi = torch.maximum(system.x_max, system.x0_max + system.xe_max)
    x_lo = torch.where(system.wrapped_mask, system.x_min, lo).numpy()
    x_hi = torch.where(system.wrapped_mask, system.x_max, hi).numpy()
    x_ref_lo, x_ref_hi = system.x_min.numpy(), system.x_max.numpy()
    return spaces.Dict(
        {
            "x": spaces.Box(x_lo, x_hi, (n,), np.float32),
            "x_ref": spaces.Box(x_ref_lo, x_ref_hi, (n,), np.float32),
            "u_ref": spaces.Box(system.u_min.numpy(), system.u_max.numpy(), (m,), np.float32),
            "t": spaces.Box(0.0, 1.0, (1,), np.float32),
        }
    )


def action_space(system: ControlAffineSystem) -> spaces.Box:
    """δu: symmetric box of U's width (any larger correction is clipped away anyway)."""
    width = (system.u_max - system.u_min).numpy()
    return spaces.Box(-width, width, (system.m,), np.float32)


def _to_numpy(obs: Observation) -> dict[str, np.ndarray]:
    return {name: value.numpy().astype(np.float32) for name, value in obs._asdict().items()}


def _as_system(system: str | ControlAffineSystem) -> ControlAffineSystem:
    return make_system(system) if isinstance(system, str) else system


class TrackingGymEnv(gym.Env):
    """One tracking episode at a time; reward 1/(1 + ‖x − x*‖) unless another is given.

    A step after the episode terminated or was truncated raises until :meth:`reset`: the
    simulator would carry on past the reference's end, with t > 1 outside the observation space.
    """

    # gymnasium declares metadata a plain attribute, which a ClassVar may not override.
    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(self, system: str | ControlAffineSystem = "car", reference_pool: int = 1024):
        self.system = _as_system(system)
        self.observation_space = observation_space(self.system)
        self.action_space = action_space(self.system)
        self._env = TrackingEnv(self.system, 1, reference_pool=reference_pool, autoreset=False)
        self._episode_over = False

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        if seed is None and self._env.state is None:
            seed = int(self.np_random.integers(0, MAX_SEED))
        obs = self._env.reset(seed)
        self._episode_over = False
        return self._single(obs), {}

    @staticmethod
    def _single(obs: Observation) -> dict[str, np.ndarray]:
        return {k: v[0] for k, v in _to_numpy(obs).items()}

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if self._episode_over:
            raise RuntimeError("episode is over; call reset()")
        delta_u = torch.as_tensor(np.asarray(action, dtype=np.float32)).reshape(1, -1)
        out = self._env.step(delta_u)
        terminated, truncated = bool(out.terminated[0]), bool(out.truncated[0])
        self._episode_over = terminated or truncated
        info = {"u": out.u[0].numpy(), "tracking_error": float(out.error[0].norm())}
        return self._single(out.obs), float(out.reward[0]), terminated, truncated, info


class TrackingVectorEnv(VectorEnv):
    """N tracking environments as one batch, auto-resetting in the same step.

    ``infos["final_obs"]`` holds the observation each environment reached before a reset and
    ``infos["_final_obs"]`` marks the environments that were reset.
    """

    # gymnasium declares metadata a plain attribute, which a ClassVar may not override.
    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.SAME_STEP}  # noqa: RUF012

    def __init__(
        self, num_envs: int = 1, system: str | ControlAffineSystem = "car", **kwargs: Any
    ) -> None:
        self.system = _as_system(system)
        self.num_envs = num_envs
        self.single_observation_space = observation_space(self.system)
        self.single_action_space = action_space(self.system)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._env = TrackingEnv(self.system, num_envs, **kwargs)

    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        if isinstance(seed, list):
            seed = seed[0]
        super().reset(seed=seed)
        if seed is None and self._env.state is None:
            seed = int(self.np_random.integers(0, MAX_SEED))
        return _to_numpy(self._env.reset(seed)), {}

    def step(
        self, actions: np.ndarray
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        out = self._env.step(torch.as_tensor(np.asarray(actions, dtype=np.float32)))
        done = (out.terminated | out.truncated).numpy()
        infos = {"final_obs": _to_numpy(out.final_obs), "_final_obs": done}
        return (
            _to_numpy(out.obs),
            out.reward.numpy().astype(np.float32),
            out.terminated.numpy(),
            out.truncated.numpy(),
            infos,
        )
