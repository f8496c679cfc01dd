"""Stable-Baselines3 over the batched simulator: N tracking environments as one SB3 ``VecEnv``.

Needs the ``sb3`` extra (``pip install "contraction-actor-critic[sb3]"``; in a clone
``pip install -e ".[sb3]"``).

    from stable_baselines3 import PPO
    from cac.eval.banks import make_bank
    from cac.eval.harness import evaluate
    from cac.integrations.sb3 import TrackingVecEnv, sb3_controller

    venv = TrackingVecEnv("car", num_envs=16, seed=0)
    model = PPO("MlpPolicy", venv, seed=0).learn(20_000)
    evaluate(venv.system, sb3_controller(model), make_bank(venv.system)).mauc_mean

Observations are one flat ``Box`` [x, x*, u*, t] of width 2n + m + 1 (so ``"MlpPolicy"``
takes them as they are), the four fields of :class:`cac.sim.tracking.Observation` at the same
step index. Actions are δu in the box of :func:`cac.sim.gym_env.action_space`; the simulator
applies u = clip_U(u* + δu). Rewards are the simulator's (PPO's 1/(1 + ‖x − x*‖) unless
another reward function is given).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, cast

import numpy as np
import torch
from gymnasium import spaces
from torch import Tensor

from cac.sim.gym_env import action_space, observation_space
from cac.sim.rewards import RewardFn, tracking_reward
from cac.sim.tracking import MAX_SEED, Observation, TrackingEnv
from cac.systems import ControlAffineSystem, make_system

try:
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.policies import BasePolicy
    from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize
    from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvStepReturn
except ImportError:
    raise ImportError(
        'cac.integrations.sb3 needs Stable-Baselines3: pip install "contraction-actor-critic[sb3]" '
        '(in a clone: pip install -e ".[sb3]")'
    ) from None

FIELDS = ("x", "x_ref", "u_ref", "t")
"""The observation's fields, in the order of the flat vector."""


def flat_observation_space(system: ControlAffineSystem) -> spaces.Box:
    """The Box of one flat observation [x, x*, u*, t]: (2n + m + 1,), bounds of each field's."""
    fields = observation_space(system)
    boxes = [cast(spaces.Box, fields[name]) for name in FIELDS]
    low = np.concatenate([box.low for box in boxes])
    high = np.concatenate([box.high for box in boxes])
    return spaces.Box(low, high, low.shape, np.float32)


def flatten(obs: Observation) -> Tensor:
    """[x, x*, u*, t]: (N, 2n + m + 1) from an observation of N environments."""
    return torch.cat([getattr(obs, name) for name in FIELDS], dim=-1)


class TrackingVecEnv(VecEnv):
    """``num_envs`` tracking environments of ``system`` as one SB3 ``VecEnv`` over one tensor.

    A finished environment starts its next episode in the same step, as SB3 expects: its info
    holds ``"terminal_observation"`` (the last observation of the episode that ended) and every
    info ``"TimeLimit.truncated"`` (the reference ended without leaving the box, so the value of
    the terminal observation is bootstrapped). The environments share one random generator: the
    first of SB3's per-environment seeds (``seed`` here, :meth:`!seed`, or ``PPO(seed=...)``)
    seeds the batch at the next :meth:`reset`, and an unseeded first reset draws a random seed.
    They share their attributes too (``get_attr``, ``set_attr``, ``env_method`` act on the batch),
    and no gymnasium wrapper lies inside (``env_is_wrapped`` is always False).
    """

    render_mode: str | None = None
    """No rendering; SB3's base class reads this before anything else is set."""

    def __init__(
        self,
        system: str | ControlAffineSystem = "car",
        num_envs: int = 16,
        *,
        seed: int | None = None,
        reference_pool: int = 1024,
        reward_fn: RewardFn = tracking_reward,
    ) -> None:
        self.system = make_system(system) if isinstance(system, str) else system
        self._env = TrackingEnv(
            self.system, num_envs, reference_pool=reference_pool, reward_fn=reward_fn
        )
        super().__init__(num_envs, flat_observation_space(self.system), action_space(self.system))
        self._actions: np.ndarray | None = None
        if seed is not None:
            self.seed(seed)

    def reset(self) -> np.ndarray:
        """Start ``num_envs`` new episodes; returns observations (N, 2n + m + 1)."""
        if any(self._options):
            raise ValueError("TrackingVecEnv takes no reset options")
        seed = self._seeds[0]
        if seed is None and self._env.state is None:
            seed = int(np.random.default_rng().integers(0, MAX_SEED, endpoint=True))
        obs = self._env.reset(seed)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return _numpy(flatten(obs))

    def step_async(self, actions: np.ndarray) -> None:
        """Remember δu: (N, m) for :meth:`step_wait`."""
        self._actions = np.asarray(actions, dtype=np.float32)

    def step_wait(self) -> VecEnvStepReturn:
        """Apply the remembered δu; returns (obs (N, 2n + m + 1), reward (N,), done (N,), infos)."""
        if self._actions is None:
            raise RuntimeError("call step_async(actions) before step_wait()")
        out = self._env.step(torch.from_numpy(self._actions))
        self._actions = None
        done = (out.terminated | out.truncated).numpy()
        # The simulator never marks an environment both terminated and truncated.
        infos: list[dict[str, Any]] = [
            {"TimeLimit.truncated": truncated} for truncated in out.truncated.tolist()
        ]
        if done.any():
            final = _numpy(flatten(out.final_obs))
            for i in np.flatnonzero(done):
                infos[i]["terminal_observation"] = final[i]
        return _numpy(flatten(out.obs)), _numpy(out.reward), done, infos

    def close(self) -> None:
        """Nothing to release: the environments live in this process's tensors."""

    def _count(self, indices: VecEnvIndices) -> int:
        return len(list(self._get_indices(indices)))

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The batch's attribute ``attr_name``, once per index."""
        return [getattr(self, attr_name)] * self._count(indices)

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set ``attr_name`` of the batch; the environments share it, so only all at once."""
        if self._count(indices) != self.num_envs:
            raise ValueError(
                f"the environments of a TrackingVecEnv share {attr_name!r}; set it on all "
                f"{self.num_envs} (indices=None)"
            )
        setattr(self, attr_name, value)

    def env_method(
        self,
        method_name: str,
        *method_args: Any,
        indices: VecEnvIndices = None,
        **method_kwargs: Any,
    ) -> list[Any]:
        """Call the batch's method ``method_name`` once; its result is given for every index."""
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result] * self._count(indices)

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        """False for every index: the batch is one tensor, with no gymnasium wrapper inside."""
        return [False] * self._count(indices)

    def _get_indices(self, indices: VecEnvIndices) -> Iterable[int]:
        chosen = list(super()._get_indices(indices))
        bad = [i for i in chosen if not 0 <= i < self.num_envs]
        if bad:
            raise IndexError(f"environment indices {bad} outside [0, {self.num_envs})")
        return chosen


class SB3Controller:
    """An SB3 policy as a :class:`cac.eval.controllers.Controller`: δu: (N, m) from ``predict``.

    Scores an SB3 model on the same banks, with the same MAUC, as every other controller
    (:func:`cac.eval.harness.evaluate`). The model must take the flat observation of
    :class:`TrackingVecEnv` for ``system``, normalised by ``normalize`` (a ``VecNormalize``
    whose statistics it was trained under, never updated here) where given; SB3 clips its
    actions to the δu box.
    """

    def __init__(
        self,
        model: BaseAlgorithm | BasePolicy,
        system: ControlAffineSystem,
        deterministic: bool,
        normalize: VecNormalize | None = None,
    ) -> None:
        expected = flat_observation_space(system).shape
        got = model.observation_space.shape
        if got != expected:
            raise ValueError(
                f"the SB3 model observes shape {got}, but a {system.name} observation "
                f"[x, x_ref, u_ref, t] has shape {expected}"
            )
        self.model, self.deterministic, self.normalize = model, deterministic, normalize

    def __call__(self, obs: Observation) -> Tensor:
        flat = _numpy(flatten(obs))
        if self.normalize is not None:
            flat = cast(np.ndarray, self.normalize.normalize_obs(flat))
        actions, _ = self.model.predict(flat, deterministic=self.deterministic)
        return torch.as_tensor(actions, dtype=obs.x.dtype)


def sb3_controller(
    model: BaseAlgorithm | BasePolicy,
    system: str | ControlAffineSystem | None = None,
    deterministic: bool = True,
    normalize: VecNormalize | None = None,
) -> SB3Controller:
    """``model`` as a controller; ``system`` defaults to that of the model's TrackingVecEnv.

    A model trained under ``VecNormalize`` sees normalised observations: that wrapper of its
    environment is found and applied (with its statistics frozen), or pass ``normalize``
    (e.g. ``VecNormalize.load(path, venv)``) for a model loaded without its environment.
    """
    env = model.get_env() if isinstance(model, BaseAlgorithm) else None
    if normalize is None and env is not None:
        normalize = _find_normalize(env)
    if system is None:
        env = None if env is None else env.unwrapped  # through VecMonitor, VecNormalize, ...
        if not isinstance(env, TrackingVecEnv):
            raise ValueError("name the system: the model was not trained on a TrackingVecEnv")
        system = env.system
    elif isinstance(system, str):
        system = make_system(system)
    if normalize is not None and not normalize.norm_obs:
        normalize = None
    return SB3Controller(model, system, deterministic, normalize)


def _find_normalize(env: VecEnv) -> VecNormalize | None:
    """The ``VecNormalize`` among ``env``'s wrappers, if any."""
    while True:
        if isinstance(env, VecNormalize):
            return env
        if not isinstance(env, VecEnvWrapper):
            return None
        env = env.venv


def _numpy(t: Tensor) -> np.ndarray:
    return t.numpy().astype(np.float32, copy=False)
