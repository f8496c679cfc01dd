"""Simulation throughput: env-steps per second of the batched simulator."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import torch
from tqdm.auto import tqdm

from cac.runtime import num_threads
from cac.sim.tracking import TrackingEnv
from cac.systems.base import ControlAffineSystem


@dataclass(frozen=True)
class Throughput:
    system: str
    num_envs: int
    steps: int
    seconds: float
    env_steps_per_s: float
    threads: int

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def measure_throughput(
    system: ControlAffineSystem,
    num_envs: int,
    steps: int = 500,
    warmup: int = 50,
    seed: int = 0,
    threads: int = 1,
    progress: bool = False,
) -> Throughput:
    """Time ``steps`` auto-resetting steps of ``num_envs`` environments under a fixed random δu.

    Everything a training loop pays per step is inside the timed region: the action check,
    the Euler step, termination, the reward, and the resets of finished episodes.
    """
    if steps < 1 or num_envs < 1 or threads < 1:
        raise ValueError("steps, num_envs and threads must be at least 1")
    generator = torch.Generator().manual_seed(seed)
    delta_u = 0.1 * torch.randn(num_envs, system.m, generator=generator)
    with num_threads(threads), torch.no_grad():
        env = TrackingEnv(system, num_envs)
        env.reset(seed)
        for _ in range(warmup):
            env.step(delta_u)
        start = time.perf_counter()
        for _ in tqdm(range(steps), desc=f"bench {system.name}", disable=not progress):
            env.step(delta_u)
        seconds = time.perf_counter() - start
    return Throughput(system.name, num_envs, steps, seconds, num_envs * steps / seconds, threads)
