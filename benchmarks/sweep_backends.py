"""Wall-clock of the same tiny sweep on the local process pool and on Ray.

    python benchmarks/sweep_backends.py [--workers 2] [--out benchmarks/results]

The sweep is 2 systems (car, turtlebot) × 2 methods (ppo, lqr) × 2 seeds, ``smoke`` preset,
in fresh directories; the Ray figure includes starting and stopping a local Ray instance
(``ray.init(num_cpus=workers)``), which is what a user pays on a laptop.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from cac.experiments.sweep import plan, run_sweep
from cac.runtime import machine_info, write_report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    rows = []
    for backend in ("local", "ray"):
        with tempfile.TemporaryDirectory() as tmp:
            jobs = plan(["car", "turtlebot"], ["ppo", "lqr"], range(2), "smoke", tmp)
            start = time.perf_counter()
            results = run_sweep(jobs, tmp, backend, args.workers, progress=False)
            seconds = time.perf_counter() - start
        job_seconds = sum(r["seconds"] for r in results)
        failed = sum(r["status"] == "failed" for r in results)
        rows.append(
            {
                "backend": backend,
                "jobs": len(jobs),
                "failed": failed,
                "seconds": seconds,
                "job_seconds": job_seconds,
            }
        )
        print(rows[-1], flush=True)
    local = rows[0]["seconds"]
    lines = [
        "| backend | jobs | failed | wall-clock (s) | sum of job times (s) | vs local |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['backend']} | {r['jobs']} | {r['failed']} | {r['seconds']:.1f} | "
            f"{r['job_seconds']:.1f} | {r['seconds'] / local:.2f}× |"
        )
    command = f"python benchmarks/sweep_backends.py --workers {args.workers}"
    title = f"Tiny sweep (8 smoke jobs) on each backend, {args.workers} workers"
    print(write_report(args.out, "sweep_backends", title, lines, machine_info(command), rows))


if __name__ == "__main__":
    main()
