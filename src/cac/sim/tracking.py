"""Batched tracking simulator: N environments as one tensor (SPEC §2, §5).

The step is a pure function (:func:`transition`) of an explicit :class:`SimState`; a thin
stateful :class:`TrackingEnv` owns the random generator and resets finished environments.
One step, in order: u = u*ₖ + δu → clip to U → Euler step → terminate if a position coordinate
reached its bound → clip to X → error and reward of the new state against x*ₖ₊₁.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple, cast

import torch
from torch import Tensor

from cac.sim.references import ReferenceBank, sample_references, uniform
from cac.sim.rewards import RewardFn, tracking_reward
from cac.sim.step_rule import clip_control, euler_step
from cac.systems.base import ControlAffineSystem

MAX_SEED = 2**32 - 1
"""Run seeds lie in [0, MAX_SEED]; evaluation banks use seeds above it, so never collide."""


class Observation(NamedTuple):
    """What a controller sees, all at the same step index k (SPEC §5; fault §12.4 avoided)."""

    x: Tensor
    """xₖ: (N, n)."""
    x_ref: Tensor
    """x*ₖ: (N, n)."""
    u_ref: Tensor
    """u*ₖ: (N, m)."""
    t: Tensor
    """k / L_max: (N, 1)."""


class SimState(NamedTuple):
    """Explicit simulator state."""

    x: Tensor
    """(N, n) current states."""
    k: Tensor
    """(N,) long: step index into each environment's reference."""
    ref: Tensor
    """(N,) long: each environment's reference, an index into the bank."""
    length: Tensor
    """(N,) long: length of each environment's reference (copied from the bank at reset)."""


class Transition(NamedTuple):
    """The result of one step, before any reset."""

    state: SimState
    """State after the step (x clipped to X, k + 1)."""
    reward: Tensor
    """(N,) reward of the new state."""
    terminated: Tensor
    """(N,) bool: a position coordinate reached its bound."""
    truncated: Tensor
    """(N,) bool: the reference ended without termination."""
    u: Tensor
    """(N, m) applied control clip_U(u* + δu)."""
    error: Tensor
    """(N, n) tracking error δx = xₖ₊₁ − x*ₖ₊₁ of the new state (angles wrapped)."""
    x_ref: Tensor
    """(N, n) x*ₖ₊₁, the reference state the new state is scored against."""
    u_ref: Tensor
    """(N, m) u*ₖ₊₁, the reference control of the next step."""


def check_seed(seed: int, name: str = "seed") -> int:
    """``seed`` if it is an integer in [0, MAX_SEED], else a ValueError naming the field."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise ValueError(f"{name} must be an integer in [0, {MAX_SEED}], got {seed!r}")
    return seed


class NonFiniteAction(ValueError):
    """A controller asked for a non-finite δu; the simulator refused it and changed nothing."""


def check_action(delta_u: Tensor, num_envs: int, m: int) -> Tensor:
    """δu as a float tensor (N, m), or a ValueError for a wrong shape or a non-finite entry."""
    if not isinstance(delta_u, Tensor):
        delta_u = torch.as_tensor(delta_u, dtype=torch.float32)
    if delta_u.shape != (num_envs, m):
        raise ValueError(f"delta_u must have shape ({num_envs}, {m}), got {tuple(delta_u.shape)}")
    # One reduction first: the sum is finite unless an entry is not (or the sum overflows).
    if not bool(torch.isfinite(delta_u.sum())):
        finite = torch.isfinite(delta_u).all(dim=-1)
        if not bool(finite.all()):
            bad = (~finite).nonzero().flatten()[:8].tolist()
            raise NonFiniteAction(
                f"delta_u is not finite in environment(s) {bad}; no state was changed"
            )
    return delta_u


def normalised_time(k: Tensor, max_steps: int, like: Tensor) -> Tensor:
    """k / L_max as a (N, 1) feature in the dtype of ``like``."""
    return (k.to(like.dtype) / max_steps).unsqueeze(-1)


def transition(
    system: ControlAffineSystem,
    bank: ReferenceBank,
    state: SimState,
    u_ref: Tensor,
    delta_u: Tensor,
    reward_fn: RewardFn,
) -> Transition:
    """One step of every environment, with u*ₖ: (N, m) as observed and δu: (N, m)."""
    u = clip_control(system, u_ref + delta_u)
    x_next, terminated = euler_step(system, state.x, u)
    k_next = state.k + 1
    # Past its reference's end (only under evaluation) an environment sees the last x*, u*.
    x_ref_next, u_ref_next = bank.at(state.ref, k_next)
    error = system.state_error(x_next, x_ref_next)
    reward = reward_fn(x_next, error)
    truncated = (k_next >= state.length) & ~terminated
    next_state = SimState(x_next, k_next, state.ref, state.length)
    return Transition(next_state, reward, terminated, truncated, u, error, x_ref_next, u_ref_next)


class StepResult(NamedTuple):
    """What :meth:`TrackingEnv.step` returns."""

    obs: Observation
    """Next observation; for finished environments, the first one of their new episode."""
    reward: Tensor
    """(N,)"""
    terminated: Tensor
    """(N,) bool"""
    truncated: Tensor
    """(N,) bool"""
    final_obs: Observation
    """Observation of the state the step reached, before any reset (for bootstrapping)."""
    u: Tensor
    """(N, m) applied control."""
    error: Tensor
    """(N, n) tracking error of the state the step reached."""


class _Starts(NamedTuple):
    """Initial conditions of future episodes, drawn in bulk (one draw per episode start)."""

    ref: Tensor
    x0: Tensor
    x_ref0: Tensor
    u_ref0: Tensor
    length: Tensor


def _generator_at(state: Tensor) -> torch.Generator:
    """A generator in the saved ``state``."""
    generator = torch.Generator()
    generator.set_state(state)
    return generator


def _fingerprint(bank: ReferenceBank) -> Tensor:
    """Float64 sums of a reference pool's x* and u*: (2,), to recognise it when drawn again."""
    return torch.stack([bank.x.double().sum(), bank.u.double().sum()])


class TrackingEnv:
    """N tracking environments of one system, stepped as one tensor.

    Each episode follows a reference drawn uniformly from a pool (sampled from the reset seed,
    or given) and starts at x₀ = x*₀ + xₑ₀, xₑ₀ ~ U(Xₑ), not clipped. With ``autoreset`` a
    finished environment starts a new episode in the same step; :meth:`reset_to` instead places
    chosen episodes for evaluation.

    Without ``autoreset`` a finished environment keeps stepping (t > 1, the last x*, u*): a
    batched evaluation steps its episodes together until the longest ends and masks the others
    (:func:`cac.eval.harness.rollout`). The single-episode Gymnasium adapter,
    :class:`cac.sim.gym_env.TrackingGymEnv`, refuses a step after the end instead.
    """

    def __init__(
        self,
        system: ControlAffineSystem,
        num_envs: int,
        *,
        references: ReferenceBank | None = None,
        reference_pool: int = 1024,
        reward_fn: RewardFn = tracking_reward,
        autoreset: bool = True,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        if references is None and reference_pool < 1:
            raise ValueError(f"reference_pool must be at least 1, got {reference_pool}")
        self.system = system
        self.num_envs = num_envs
        self.reward_fn = reward_fn
        self.autoreset = autoreset
        self._fixed_references = references
        self._pool_size = reference_pool
        self.generator = torch.Generator()
        self.bank: ReferenceBank | None = references
        self._bank_draw: Tensor | None = None
        self.state: SimState | None = None
        self._obs: Observation | None = None
        self._starts: _Starts | None = None
        self._next_start = 0

    def resample_references(self) -> None:
        """Draw a fresh reference pool from the environment's generator."""
        # The generator's state before the draw is all a saved state needs to draw it again.
        self._bank_draw = self.generator.get_state()
        self.bank = sample_references(self.system, self._pool_size, self.generator)
        self._starts = None

    def _episode_starts(self, ref: Tensor, x_err: Tensor) -> _Starts:
        # Callers reach this only once a bank is set (given, resampled or checked by reset_to).
        assert self.bank is not None
        x_ref0, u_ref0 = self.bank.x[ref, 0], self.bank.u[ref, 0]
        x0 = self.system.wrap(x_ref0 + x_err)
        return _Starts(ref, x0, x_ref0, u_ref0, self.bank.length[ref])

    def _draw_starts(self, count: int) -> _Starts:
        """The next ``count`` random episode starts, taken from a queue refilled in bulk."""
        if self._starts is None or self._next_start + count > self._starts.ref.shape[0]:
            size = max(count, self.num_envs, 256)
            assert self.bank is not None  # reset() resamples the pool before drawing starts
            ref = torch.randint(self.bank.size, (size,), generator=self.generator)
            s = self.system
            x_err = uniform(s.xe_min, s.xe_max, size, self.generator)
            self._starts, self._next_start = self._episode_starts(ref, x_err), 0
        i, self._next_start = self._next_start, self._next_start + count
        return _Starts(*(t[i : i + count] for t in self._starts))

    def _restarts(self, idx: Tensor) -> _Starts:
        """The new episodes of the finished environments ``idx`` (ascending)."""
        return self._draw_starts(idx.shape[0])

    def _begin(self, starts: _Starts) -> Observation:
        k = torch.zeros_like(starts.ref)
        self.state = SimState(starts.x0, k, starts.ref, starts.length)
        t = torch.zeros(self.num_envs, 1, dtype=starts.x0.dtype)
        self._obs = Observation(starts.x0, starts.x_ref0, starts.u_ref0, t)
        return self._obs

    def reset(self, seed: int | None = None) -> Observation:
        """Start N new episodes; ``seed`` (in [0, 2³² − 1]) makes everything after it repeatable."""
        if seed is not None:
            self.generator.manual_seed(check_seed(seed))
        if self._fixed_references is None:
            self.resample_references()
        self._starts = None
        return self._begin(self._draw_starts(self.num_envs))

    def reset_to(self, ref: Tensor, x_err: Tensor) -> Observation:
        """Start the episodes x₀ = x*₀[ref] + x_err. ref: (N,) long, x_err: (N, n)."""
        if self.bank is None:
            raise RuntimeError("reset_to needs an environment built with references")
        ref = torch.as_tensor(ref, dtype=torch.long)
        n = self.system.n
        if ref.shape != (self.num_envs,) or x_err.shape != (self.num_envs, n):
            raise ValueError(
                f"reset_to needs ref ({self.num_envs},) and x_err ({self.num_envs}, {n})"
            )
        if bool(((ref < 0) | (ref >= self.bank.size)).any()):
            raise ValueError(f"reference index out of range [0, {self.bank.size})")
        return self._begin(self._episode_starts(ref, x_err))

    def state_dict(self) -> dict[str, object]:
        """Everything needed to continue exactly where the environment is (for resuming runs).

        A sampled reference pool is saved as the generator state it was drawn from and a
        fingerprint (its float64 sums), not as its tensors: the pool is ~90% of a checkpoint
        otherwise (5 MB for the Car's 1 024 references). A given pool is saved whole."""
        if self.state is None:
            raise RuntimeError("call reset() before saving the environment")
        # A reset sets the bank and the observation together with the state.
        assert self.bank is not None and self._obs is not None
        if self._bank_draw is not None:
            bank: dict[str, object] = {
                "draw": self._bank_draw,
                "size": self.bank.size,
                "sums": _fingerprint(self.bank),
            }
        else:
            bank = {"x": self.bank.x, "u": self.bank.u, "length": self.bank.length}
        return {
            "generator": self.generator.get_state(),
            "bank": bank,
            "state": list(self.state),
            "obs": list(self._obs),
            "starts": None if self._starts is None else list(self._starts),
            "next_start": self._next_start,
        }

    def load_state_dict(self, state: dict[str, object]) -> None:
        """Restore a :meth:`state_dict` of an environment of the same system and size."""
        # The value types are those :meth:`state_dict` wrote.
        sim = SimState(*cast(list[Tensor], state["state"]))
        if sim.x.shape != (self.num_envs, self.system.n):
            raise ValueError(
                f"saved environment has states {tuple(sim.x.shape)}, "
                f"expected ({self.num_envs}, {self.system.n})"
            )
        saved = cast(dict[str, Tensor], state["bank"])
        draw = saved.get("draw")
        if draw is not None:
            if self._fixed_references is not None:
                raise ValueError(
                    "saved environment drew its references; this one was given its own"
                )
            if int(saved["size"]) != self._pool_size:
                raise ValueError(
                    f"saved environment drew a pool of {int(saved['size'])} references, "
                    f"this one draws {self._pool_size}"
                )
            bank = sample_references(self.system, self._pool_size, _generator_at(draw))
            if not torch.equal(_fingerprint(bank), saved["sums"]):
                warnings.warn(
                    "the reference pool drawn again to resume differs from the saved run's in "
                    f"its last digits (sums {_fingerprint(bank).tolist()} against "
                    f"{saved['sums'].tolist()}: another CPU or torch version?); the run goes on "
                    "with the pool drawn here and will not match an uninterrupted run exactly",
                    stacklevel=2,
                )
        else:  # a given pool, or a checkpoint written before pools were saved as their draw
            bank = ReferenceBank(**saved)
        self.generator.set_state(cast(Tensor, state["generator"]))
        self.bank, self._bank_draw = bank, draw
        self.state, self._obs = sim, Observation(*cast(list[Tensor], state["obs"]))
        starts = cast(list[Tensor] | None, state["starts"])
        self._starts = None if starts is None else _Starts(*starts)
        self._next_start = int(cast(int, state["next_start"]))

    def observation(self) -> Observation:
        """The current observation."""
        if self._obs is None:
            raise RuntimeError("call reset() before using the environment")
        return self._obs

    def step(self, delta_u: Tensor) -> StepResult:
        """Apply u = clip_U(u*ₖ + δu) in every environment. delta_u: (N, m), finite."""
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        # A reset sets the bank and the observation together with the state.
        assert self.bank is not None and self._obs is not None
        delta_u = check_action(delta_u, self.num_envs, self.system.m)
        tr = transition(
            self.system, self.bank, self.state, self._obs.u_ref, delta_u, self.reward_fn
        )
        state = tr.state
        t = normalised_time(state.k, self.bank.max_steps, state.x)
        final_obs = obs = Observation(state.x, tr.x_ref, tr.u_ref, t)
        done = tr.terminated | tr.truncated
        if self.autoreset and bool(done.any()):
            idx = done.nonzero().flatten()
            new = self._restarts(idx)
            x, x_ref, u_ref = state.x.clone(), tr.x_ref.clone(), tr.u_ref.clone()
            ref, length = state.ref.clone(), state.length.clone()
            x[idx], x_ref[idx], u_ref[idx] = new.x0, new.x_ref0, new.u_ref0
            ref[idx], length[idx] = new.ref, new.length
            state = SimState(x, state.k.masked_fill(done, 0), ref, length)
            obs = Observation(x, x_ref, u_ref, t.masked_fill(done.unsqueeze(-1), 0.0))
        self.state, self._obs = state, obs
        return StepResult(obs, tr.reward, tr.terminated, tr.truncated, final_obs, tr.u, tr.error)
