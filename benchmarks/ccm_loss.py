"""Time of one CMG loss + backward pass at batch 1024 on every system (one thread).

    python benchmarks/ccm_loss.py [--batch 1024] [--repeats 20] [--out benchmarks/results]

Two figures per system, both with the learned model's networks (f̂, B̂: (256, 256)) and a
policy (64, 64), as CAC's CMG update uses them: "loss + backward" is Eq. (9) with the model and
policy terms precomputed (residuals, L_PD, ‖C_W2‖, entropy, backward); "full update" adds
the Jacobians ∂f̂/∂x, ∂B̂/∂x, B⊥ and K = ∂δu/∂x, and the Adam step. Median over ``repeats``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from cac.certificates.ccm import closed_loop
from cac.certificates.losses import CCMLossConfig, ccm_loss
from cac.certificates.metric import MetricGenerator
from cac.models.dynamics import DynamicsModel, LearnedSystem
from cac.models.policy import GaussianPolicy, PolicyConfig
from cac.runtime import machine_info, num_threads, write_report
from cac.sim.references import uniform
from cac.systems import available_systems, make_system


def _median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def measure(name: str, batch: int, repeats: int) -> dict[str, object]:
    system = make_system(name)
    torch.manual_seed(0)
    learned = LearnedSystem(system.spec, DynamicsModel(system.n, system.m))
    policy = GaussianPolicy(PolicyConfig(name), system)
    cmg = MetricGenerator.for_system(system)
    optimiser = torch.optim.Adam(cmg.parameters(), lr=1e-3)
    generator = torch.Generator().manual_seed(0)
    x = uniform(system.x_min, system.x_max, batch, generator)
    x_ref = uniform(system.x_min, system.x_max, batch, generator)
    u_ref = system.u_base.expand(batch, system.m)
    t = torch.rand(batch, 1, generator=generator)
    error = system.state_error(x, x_ref)
    config = CCMLossConfig()
    loop = closed_loop(learned, x, x_ref, u_ref, policy.mean, t).detached()

    def loss_backward(current=loop) -> None:
        with torch.no_grad():
            M = cmg.M(x)
        loss = ccm_loss(cmg.sampler(x, generator), current, x, error, config, cmg.entropy(x), M)
        optimiser.zero_grad(set_to_none=True)
        loss.total.backward()

    def full_update() -> None:
        loss_backward(closed_loop(learned, x, x_ref, u_ref, policy.mean, t).detached())
        optimiser.step()

    return {
        "system": name,
        "batch": batch,
        "loss_backward_ms": _median_ms(loss_backward, repeats),
        "full_update_ms": _median_ms(full_update, repeats),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    rows = []
    with num_threads(1):
        for name in available_systems():
            rows.append(measure(name, args.batch, args.repeats))
            print(rows[-1], flush=True)
    lines = [
        "| system | n | m | loss + backward (ms) | full CMG update (ms) |",
        "|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        s = make_system(str(r["system"]))
        lines.append(
            f"| {r['system']} | {s.n} | {s.m} | {r['loss_backward_ms']:.1f} | "
            f"{r['full_update_ms']:.1f} |"
        )
    command = f"python benchmarks/ccm_loss.py --batch {args.batch} --repeats {args.repeats}"
    title = f"CMG loss (Eq. 9) + backward at batch {args.batch}, one thread"
    print(write_report(args.out, "ccm_loss", title, lines, machine_info(command), rows))


if __name__ == "__main__":
    main()
