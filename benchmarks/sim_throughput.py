"""Simulation throughput of every system at N = 1, 256, 4096 environments on one thread.

    python benchmarks/sim_throughput.py [--steps 500] [--repeats 3] [--out benchmarks/results]

Prints a Markdown table and writes it, with the raw numbers and the machine, to
``sim_throughput.md`` and ``sim_throughput.json``. Each figure is the best of ``repeats`` timed
runs (the machine is shared, so the best run is the least disturbed one).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cac.runtime import machine_info, write_report
from cac.sim.throughput import measure_throughput
from cac.systems import available_systems, make_system

SIZES = (1, 256, 4096)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()

    rows = []
    for name in available_systems():
        system = make_system(name)
        for n in SIZES:
            runs = [measure_throughput(system, n, args.steps, seed=r) for r in range(args.repeats)]
            best = max(runs, key=lambda r: r.env_steps_per_s)
            rows.append(best.as_dict())
            print(f"{name:<13} N={n:<5} {best.env_steps_per_s / 1e6:8.3f} M env-steps/s")

    machine = machine_info(
        f"python benchmarks/sim_throughput.py --steps {args.steps} --repeats {args.repeats}"
    )
    table = ["| system | " + " | ".join(f"N = {n}" for n in SIZES) + " |"]
    table.append("|---|" + "---:|" * len(SIZES))
    for name in available_systems():
        cells = [r for r in rows if r["system"] == name]
        table.append(
            f"| {name} | "
            + " | ".join(f"{r['env_steps_per_s'] / 1e6:.3f} M/s" for r in cells)
            + " |"
        )
    text = write_report(
        args.out,
        "sim_throughput",
        "Simulation throughput (env-steps per second, one thread)",
        table,
        machine,
        rows,
    )
    print(text)


if __name__ == "__main__":
    main()
