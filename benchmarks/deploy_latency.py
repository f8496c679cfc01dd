"""Per-step latency of an exported ONNX controller (onnxruntime, one thread) vs the torch policy.

    python benchmarks/deploy_latency.py [--runs benchmarks/runs] [--out benchmarks/results]

For each system, the CAC run of seed 0 under ``--runs`` is exported with ``cac export`` and
both controllers are timed on one state (median of 2000 calls after 200 warm-up calls). The
torch figure times :class:`PolicyController` (δu only); the ONNX figure times
:meth:`OnnxController.control`, which also adds u*, clamps to U and converts from numpy.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from cac.deploy import load
from cac.deploy.export import export_run
from cac.eval.timing import inference_time_ms
from cac.models.policy import PolicyController, load_policy
from cac.runtime import machine_info, write_report
from cac.sim.tracking import Observation
from cac.systems import available_systems, make_system


def onnx_ms(controller, x, x_ref, u_ref, t, warmup=200, repeats=2000) -> float:
    for _ in range(warmup):
        controller.control(x, x_ref, u_ref, t)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        controller.control(x, x_ref, u_ref, t)
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=Path, default=Path(__file__).parent / "runs")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in available_systems():
            run = args.runs / f"{name}-cac-0"
            if not (run / "policy.pt").is_file():
                continue
            system = make_system(name)
            path = Path(tmp) / f"{name}.onnx"
            export_run(run, path)
            onnx = load(path)
            x = ((system.x_min + system.x_max) / 2).numpy()
            u_ref = system.u_base.numpy()
            obs = Observation(
                *(torch.from_numpy(a)[None] for a in (x, x, u_ref)), torch.zeros(1, 1)
            )
            torch_ms = inference_time_ms(PolicyController(load_policy(run / "policy.pt")), obs)
            rows.append(
                {
                    "system": name,
                    "torch_ms": torch_ms,
                    "onnx_ms": onnx_ms(onnx, x, x, u_ref, np.float32(0.0)),
                }
            )
            print(rows[-1], flush=True)
    lines = ["| system | torch policy (ms) | ONNX runtime (ms) |", "|---|---:|---:|"]
    lines += [f"| {r['system']} | {r['torch_ms']:.4f} | {r['onnx_ms']:.4f} |" for r in rows]
    command = "python benchmarks/deploy_latency.py"
    title = "Single-state inference latency: torch policy vs exported ONNX controller (1 thread)"
    print(write_report(args.out, "deploy_latency", title, lines, machine_info(command), rows))


if __name__ == "__main__":
    main()
