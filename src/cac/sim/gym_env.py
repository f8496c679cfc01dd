"""Gymnasium adapters: one tracking task as ``gymnasium.Env`` and N of them as a ``VectorEnv``.

The vector environment autoresets in gymnasium's SAME_STEP mode (the default) or NEXT_STEP mode
(``gym.make_vec(id, num_envs, vectorization_mode="vector_entry_point", autoreset_mode=...)``),
the one gymnasium's vector observation wrappers need.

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
from torch import Tensor

from cac.sim.tracking import MAX_SEED, Observation, SimState, TrackingEnv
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


AUTORESET_MODES = (AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP)
"""The gymnasium autoreset modes :class:`TrackingVectorEnv` offers."""


def _autoreset_mode(mode: str | AutoresetMode) -> AutoresetMode:
    """``mode`` as an :class:`AutoresetMode`, or a ValueError naming the modes offered."""
    choices = ", ".join(m.value for m in AUTORESET_MODES)
    try:
        parsed = AutoresetMode(mode)
    except ValueError:
        raise ValueError(f"autoreset_mode must be one of {choices}, got {mode!r}") from None
    if parsed not in AUTORESET_MODES:
        raise ValueError(f"autoreset_mode must be one of {choices}, got {parsed.value!r}")
    return parsed


class TrackingVectorEnv(VectorEnv):
    """N tracking environments as one batch, in either of gymnasium's autoreset modes.

    ``autoreset_mode`` (``gym.make_vec(..., autoreset_mode=...)`` passes it on) follows
    https://farama.org/Vector-Autoreset-Mode and is advertised in ``metadata["autoreset_mode"]``:

    - ``SAME_STEP`` (the default): a finished environment starts its next episode in the step
      that ended the last one. ``infos["final_obs"]`` holds the observation each environment
      reached before a reset and ``infos["_final_obs"]`` marks the environments that were reset.
    - ``NEXT_STEP``: the step that ends an episode returns its last observation; the next step
      ignores that environment's action and returns the first observation of its new episode,
      with reward 0 and neither terminated nor truncated. gymnasium's vector observation
      wrappers (``FlattenObservation``, ``NormalizeObservation``) accept only this mode.

    Both modes step the same simulator (:class:`cac.sim.tracking.TrackingEnv`, which resets in
    the same step), so one environment's episodes are the same in both, unless a new episode
    could end in its very first step (NEXT_STEP then draws one start that it never uses).
    """

    # gymnasium declares metadata a plain attribute, which a ClassVar may not override.
    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.SAME_STEP}  # noqa: RUF012

    def __init__(
        self,
        num_envs: int = 1,
        system: str | ControlAffineSystem = "car",
        *,
        autoreset_mode: str | AutoresetMode = AutoresetMode.SAME_STEP,
        **kwargs: Any,
    ) -> None:
        if "autoreset" in kwargs:
            raise TypeError("TrackingVectorEnv always resets; choose how with autoreset_mode")
        self.autoreset_mode = _autoreset_mode(autoreset_mode)
        self.metadata = {"autoreset_mode": self.autoreset_mode}
        self.system = _as_system(system)
        self.num_envs = num_envs
        self.single_observation_space = observation_space(self.system)
        self.single_action_space = action_space(self.system)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._env = TrackingEnv(self.system, num_envs, **kwargs)
        self._resetting = np.zeros(num_envs, dtype=bool)
        """NEXT_STEP: the environments whose next step is their reset."""

    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        if isinstance(seed, list):
            seed = seed[0]
        super().reset(seed=seed)
        if seed is None and self._env.state is None:
            seed = int(self.np_random.integers(0, MAX_SEED))
        self._resetting[:] = False
        return _to_numpy(self._env.reset(seed)), {}

    def step(
        self, actions: np.ndarray
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        delta_u = torch.as_tensor(np.asarray(actions, dtype=np.float32))
        if self.autoreset_mode is AutoresetMode.NEXT_STEP:
            return self._step_next(delta_u)
        out = self._env.step(delta_u)
        done = (out.terminated | out.truncated).numpy()
        infos = {"final_obs": _to_numpy(out.final_obs), "_final_obs": done}
        return (
            _to_numpy(out.obs),
            out.reward.numpy().astype(np.float32),
            out.terminated.numpy(),
            out.truncated.numpy(),
            infos,
        )

    def _step_next(
        self, delta_u: Tensor
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One NEXT_STEP step over the simulator, which already reset the finished environments.

        Those stand at the start of their new episode since the step that ended the last one;
        the batch steps them too (with δu = 0: their action is ignored, and may be anything),
        and their rows are then put back, so their first action acts on the first observation.
        """
        held = torch.from_numpy(self._resetting.copy())
        holding = bool(held.any())
        if holding:
            # A wrong shape is left for the simulator to name; an ignored action may be NaN.
            if delta_u.shape == (self.num_envs, self.system.m):
                delta_u = delta_u.masked_fill(held[:, None], 0.0)
            assert self._env.state is not None  # a reset came before the step that ended one
            state0, obs0 = self._env.state, self._env.observation()
        out = self._env.step(delta_u)
        obs, reward = out.final_obs, out.reward
        terminated, truncated = out.terminated, out.truncated
        if holding:
            obs = self._put_back(held, state0, obs0, obs)
            reward = reward.masked_fill(held, 0.0)
            terminated, truncated = terminated & ~held, truncated & ~held
        self._resetting = (terminated | truncated).numpy()
        return (
            _to_numpy(obs),
            reward.numpy().astype(np.float32),
            terminated.numpy(),
            truncated.numpy(),
            {},
        )

    def _put_back(
        self, held: Tensor, state0: SimState, obs0: Observation, obs: Observation
    ) -> Observation:
        """Undo the step in the ``held`` rows of the simulator and of ``obs``, the step's result.

        A held environment that happens to end in the discarded step has drawn a start it never
        uses; starts are independent draws, so the law of the episodes is unchanged.
        """
        env = self._env
        assert env.state is not None  # the simulator has just stepped
        env.state = SimState(*(_rows(held, *pair) for pair in zip(state0, env.state, strict=True)))
        # The simulator's observation is its own (TrackingEnv has no setter, and load_state_dict
        # would rebuild the reference bank every step); this adapter of the same package puts
        # it back together with the state.
        env._obs = Observation(
            *(_rows(held, *pair) for pair in zip(obs0, env.observation(), strict=True))
        )
        return Observation(*(_rows(held, *pair) for pair in zip(obs0, obs, strict=True)))


def _rows(mask: Tensor, where_true: Tensor, where_false: Tensor) -> Tensor:
    """Rows of ``where_true`` where ``mask``: (N,) is set, else of ``where_false``: (N, …)."""
    return torch.where(mask.view(-1, *(1,) * (where_true.dim() - 1)), where_true, where_false)
