"""Per-step inference time of a controller: one state, one thread, after warm-up (SPEC §10)."""

from __future__ import annotations

import statistics
import time

import torch

from cac.eval.controllers import Controller
from cac.runtime import num_threads
from cac.sim.tracking import Observation


def inference_time_ms(
    controller: Controller, obs: Observation, warmup: int = 50, repeats: int = 500
) -> float:
    """Median wall-clock (ms) of ``controller`` on the first state of ``obs`` alone."""
    single = Observation(*(field[:1] for field in obs))
    times = []
    with num_threads(1), torch.no_grad():
        for _ in range(warmup):
            controller(single)
        for _ in range(repeats):
            start = time.perf_counter()
            controller(single)
            times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)
