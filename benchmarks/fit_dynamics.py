"""Held-out error and training time of the learned dynamics model on every system.

    python benchmarks/fit_dynamics.py [--steps 4000] [--out benchmarks/results]

Runs ``cac fit-dynamics``'s procedure per system (default config, seed 0) and writes
``fit_dynamics.md`` / ``fit_dynamics.json``. Target (SPEC §6): held-out MSE ≤ 0.1 on every
system in under 3 minutes each on a 2-core machine.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cac.algos.fit_dynamics import DynamicsConfig, fit_and_report
from cac.runtime import machine_info, write_report
from cac.systems import available_systems


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=DynamicsConfig.steps)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    rows = []
    for name in available_systems():
        m = fit_and_report(DynamicsConfig(system=name, steps=args.steps)).metrics
        rows.append(m)
        print({k: round(v, 4) if isinstance(v, float) else v for k, v in m.items()}, flush=True)
    lines = [
        "| system | held-out MSE | held-out rel. error | uniform X×U MSE | uniform rel. error "
        "| collect (s) | train (s) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for m in rows:
        lines.append(
            f"| {m['system']} | {m['heldout_mse']:.4f} | {m['heldout_rel_error']:.3f} | "
            f"{m['uniform_mse']:.4f} | {m['uniform_rel_error']:.3f} | "
            f"{m['collect_seconds']:.1f} | {m['train_seconds']:.1f} |"
        )
    machine = machine_info(f"python benchmarks/fit_dynamics.py --steps {args.steps}")
    text = write_report(
        args.out,
        "fit_dynamics",
        "Learned dynamics: held-out error per system (seed 0)",
        lines,
        machine,
        rows,
    )
    print(text)


if __name__ == "__main__":
    main()
