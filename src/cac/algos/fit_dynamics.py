"""Learn the control-affine model from simulator transitions (paper §3.1, Eq. 8; SPEC §6).

The learner sees the robot only through :class:`StepOnlySimulator`: it resets and steps the
tracking simulator with reference controls plus Gaussian noise and labels each transition with
ẋ ≈ (x⁺ − x)/dt. It never calls a system's f or B (it refuses to be handed a system).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from cac.io import atomic_write, write_json
from cac.models.dynamics import DynamicsModel, LearnedSystem
from cac.models.mlp import check_widths
from cac.rundir import read_json
from cac.sim.references import uniform
from cac.sim.step_rule import euler_step
from cac.sim.tracking import TrackingEnv, check_seed
from cac.systems import make_system
from cac.systems.base import ControlAffineSystem, SystemSpec


@dataclass(frozen=True)
class DynamicsConfig:
    """Configuration of :func:`fit_dynamics`."""

    system: str = "car"
    """Registry name of the system whose simulator provides the data."""
    seed: int = 0
    """Seeds the training data, the held-out data (other streams) and the networks."""
    train_transitions: int = 200_000
    """Labelled transitions to train on (invalid ones, clipped or terminal, are dropped)."""
    heldout_transitions: int = 20_000
    """Transitions for the held-out figures, drawn like the training data from other seeds."""
    num_envs: int = 1024
    """Simulated environments stepped together while collecting."""
    noise: float = 0.5
    """Std of the Gaussian δu added to u*, as a fraction of U's half-width."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layers of f̂ and B̂ (Tanh)."""
    batch_size: int = 1024
    """Training transitions per gradient step."""
    lr: float = 1e-3
    """Adam learning rate (cosine-decayed to 0 over ``steps``)."""
    steps: int = 4000
    """Gradient steps."""

    def __post_init__(self) -> None:
        check_seed(self.seed, "seed")
        check_widths("hidden", self.hidden)
        for name in ("train_transitions", "heldout_transitions", "num_envs", "batch_size", "steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not self.noise >= 0:
            raise ValueError(f"noise must be non-negative, got {self.noise}")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}")


class StepOnlySimulator:
    """The tracking simulator as the dynamics learner may use it: reset, step, task constants.

    The system's dynamics stay behind the simulator; only its boxes, dt and state geometry
    (wrapped angles) are exposed.
    """

    def __init__(self, system: ControlAffineSystem, num_envs: int) -> None:
        self._env = TrackingEnv(system, num_envs)
        self._geometry = system
        self.spec: SystemSpec = system.spec
        self.num_envs = num_envs
        self.u_half_width = (system.u_max - system.u_min) / 2
        self.x_min, self.x_max = system.x_min, system.x_max
        self.steps_taken = 0
        """Simulated env-steps so far (they count toward a training budget)."""

    def reset(self, seed: int) -> Tensor:
        """Start new episodes; returns the states x: (N, n)."""
        return self._env.reset(seed).x

    def step(self, delta_u: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Apply u* + δu. Returns (x before, applied u, x⁺ reached, valid) for the N envs.

        ``valid`` is false where the step terminated or the state was clipped to X, where
        (x⁺ − x)/dt is not ẋ.
        """
        x = self._env.observation().x
        out = self._env.step(delta_u)
        self.steps_taken += self.num_envs
        x_next = out.final_obs.x
        inside = (x_next > self.x_min) & (x_next < self.x_max) | self._geometry.wrapped_mask
        valid = ~out.terminated & inside.all(dim=-1)
        return x, out.u, x_next, valid

    def difference(self, x_next: Tensor, x: Tensor) -> Tensor:
        """x⁺ − x with wrapped angles wrapped to (−π, π]."""
        return self._geometry.state_error(x_next, x)


class Transitions(NamedTuple):
    """Labelled transitions."""

    x: Tensor
    """(K, n)"""
    u: Tensor
    """(K, m) applied controls."""
    xdot: Tensor
    """(K, n) finite-difference labels (x⁺ − x)/dt."""


def collect_transitions(sim: StepOnlySimulator, count: int, noise: float, seed: int) -> Transitions:
    """``count`` valid transitions under u = u* + δu, δu ~ N(0, (noise·half-width(U))²)."""
    if isinstance(sim, (ControlAffineSystem, TrackingEnv)):
        raise TypeError(
            "the dynamics learner takes a StepOnlySimulator, not a system or its environment: "
            "it must never see the true f and B"
        )
    generator = torch.Generator().manual_seed(seed)
    sim.reset(seed)
    xs, us, xdots, have = [], [], [], 0
    while have < count:
        delta_u = (
            noise * sim.u_half_width * torch.randn(sim.num_envs, sim.spec.m, generator=generator)
        )
        x, u, x_next, valid = sim.step(delta_u)
        xs.append(x[valid])
        us.append(u[valid])
        xdots.append(sim.difference(x_next[valid], x[valid]) / sim.spec.dt)
        have += int(valid.sum())
    return Transitions(*(torch.cat(t)[:count] for t in (xs, us, xdots)))


def _streams(seed: int) -> tuple[int, int, int]:
    """Independent seeds for the training data, the held-out data and the networks."""
    states = np.random.SeedSequence(seed).generate_state(3)
    return tuple(int(s) for s in states)  # type: ignore[return-value]


def model_errors(model: DynamicsModel, data: Transitions) -> dict[str, float]:
    """MSE of ẋ̂ and mean relative error ‖ẋ̂ − ẋ‖ / ‖ẋ‖ on ``data``."""
    with torch.no_grad():
        pred = model(data.x, data.u)
    err = pred - data.xdot
    rel = err.norm(dim=-1) / data.xdot.norm(dim=-1).clamp_min(1e-6)
    return {"mse": float((err * err).mean()), "rel_error": float(rel.mean())}


def uniform_transitions(system: ControlAffineSystem, count: int, seed: int) -> Transitions:
    """Evaluation only: x ~ U(X), u ~ U(U), labelled by one step of the simulator's step rule
    (clipped steps dropped). The learner never uses this."""
    generator = torch.Generator().manual_seed(seed)
    x = uniform(system.x_min, system.x_max, count, generator)
    u = uniform(system.u_min, system.u_max, count, generator)
    x_next, terminated = euler_step(system, x, u)
    inside = (x_next > system.x_min) & (x_next < system.x_max) | system.wrapped_mask
    valid = ~terminated & inside.all(dim=-1)
    xdot = system.state_error(x_next, x) / system.dt
    return Transitions(x[valid], u[valid], xdot[valid])


class FitResult(NamedTuple):
    model: DynamicsModel
    metrics: dict[str, Any]
    train_states: Tensor
    """(K, n) the states of the training transitions (SD-LQR fits its factorisation there)."""


def fit_dynamics(
    config: DynamicsConfig, sim: StepOnlySimulator, progress: bool = False
) -> FitResult:
    """Train f̂, B̂ on Eq. (8) from transitions of ``sim``; report held-out errors."""
    data_seed, heldout_seed, net_seed = _streams(config.seed)
    start = time.perf_counter()
    train = collect_transitions(sim, config.train_transitions, config.noise, data_seed)
    heldout = collect_transitions(sim, config.heldout_transitions, config.noise, heldout_seed)
    collect_s = time.perf_counter() - start

    torch.manual_seed(net_seed)
    generator = torch.Generator().manual_seed(net_seed)
    model = DynamicsModel(sim.spec.n, sim.spec.m, config.hidden)
    model.set_scales(sim.x_min, sim.x_max, train.xdot.std(dim=0), sim.u_half_width)
    optimiser = torch.optim.Adam(model.parameters(), lr=config.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, config.steps)
    bar = tqdm(range(config.steps), desc=f"fit {sim.spec.name}", disable=not progress)
    for _ in bar:
        idx = torch.randint(train.x.shape[0], (config.batch_size,), generator=generator)
        loss = ((model(train.x[idx], train.u[idx]) - train.xdot[idx]) ** 2).sum(-1).mean()
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        schedule.step()
        if not torch.isfinite(loss):
            raise RuntimeError("dynamics loss became non-finite; lower lr")
    train_s = time.perf_counter() - start - collect_s
    held = model_errors(model, heldout)
    metrics = {
        "system": sim.spec.name,
        "heldout_mse": held["mse"],
        "heldout_rel_error": held["rel_error"],
        "train_mse": model_errors(model, train)["mse"],
        "collect_seconds": collect_s,
        "train_seconds": train_s,
    }
    return FitResult(model, metrics, train.x)


def save_dynamics(out: str | Path, config: DynamicsConfig, result: FitResult) -> Path:
    """Write ``model.pt`` (state dict), ``config.json`` and ``metrics.json`` atomically."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "config.json", dataclasses.asdict(config))
    atomic_write(out / "model.pt", lambda p: torch.save(result.model.state_dict(), p))
    write_json(out / "metrics.json", result.metrics)
    return out


def load_dynamics(directory: str | Path) -> LearnedSystem:
    """The learned system saved by :func:`save_dynamics` in ``directory``."""
    directory = Path(directory)
    config_path, model_path = directory / "config.json", directory / "model.pt"
    if not config_path.is_file() or not model_path.is_file():
        raise FileNotFoundError(f"{directory} holds no dynamics model (config.json, model.pt)")
    raw = read_json(config_path)
    if not isinstance(raw, dict):
        raise ValueError(f"{config_path}: not a dynamics config (a JSON object)")
    raw["hidden"] = tuple(raw.get("hidden", ()))
    try:
        config = DynamicsConfig(**raw)
    except TypeError as e:
        raise ValueError(f"{config_path}: not a dynamics config ({e})") from None
    spec = make_system(config.system).spec
    model = DynamicsModel(spec.n, spec.m, config.hidden)
    try:
        state = torch.load(model_path, weights_only=True)
        model.load_state_dict(state)
    except Exception as e:  # corrupt file or a model of another shape
        raise ValueError(f"{model_path}: cannot load the dynamics model ({e})") from None
    model.eval()
    return LearnedSystem(spec, model)


def fit_and_report(config: DynamicsConfig, progress: bool = False) -> FitResult:
    """Fit on ``config.system`` and add the harder uniform-over-X×U figures to the metrics."""
    system = make_system(config.system)
    result = fit_dynamics(config, StepOnlySimulator(system, config.num_envs), progress)
    uniform_data = uniform_transitions(
        system, config.heldout_transitions, _streams(config.seed)[1] + 1
    )
    errors = model_errors(result.model, uniform_data)
    result.metrics["uniform_mse"] = errors["mse"]
    result.metrics["uniform_rel_error"] = errors["rel_error"]
    return result
