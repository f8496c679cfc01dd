"""How wide the trained Gaussian policies are: their std against the control range.

    python benchmarks/policy_spread.py --system car
        --runs benchmarks/runs/paper,benchmarks/runs/contraction

The simulator clips every command to U, so a policy whose std outgrows U explores almost only
at the bounds, and its mean can follow past them: the deterministic controller is then
bang-bang. For each finished run (``ROOT/runs/SYSTEM/ALGO/seedS``, S < ``--seeds``) the policy's
std σ = u_scale·exp(log σ) is divided by U's half range, per input, and its largest input
reported: median (min–max) over seeds. Writes ``benchmarks/results/policy_spread.md``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from cac.experiments.sweep import job_dir
from cac.rundir import RunPaths
from cac.runtime import machine_info, publish

METHODS = ("cac", "ppo", "cac-fixed-metric")


def spread(path: Path) -> float:
    """max over inputs of σ / ((u_max − u_min) / 2) of the policy saved at ``path``."""
    from cac.models.policy import load_policy
    from cac.systems import make_system

    policy = load_policy(path)
    system = make_system(policy.config.system)
    half = (system.u_max - system.u_min).float() / 2
    return float((policy.encoder.u_scale * policy.log_std.exp() / half).detach().max())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--system", default="car")
    parser.add_argument("--algos", default=",".join(METHODS))
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--runs", default="benchmarks/runs/paper,benchmarks/runs/contraction")
    parser.add_argument("--out", default="benchmarks/results/policy_spread.md")
    args = parser.parse_args(argv)
    lines = [
        "# The trained policies' std against the control range",
        "",
        f"Command: `{' '.join(['python', *sys.argv])}` (see the script's docstring). σ ÷ half "
        "of U's range, the largest input: median (min–max) over seeds.",
        "",
        "| runs | system | method | seeds | σ ÷ half range |",
        "|---|---|---|---:|---:|",
    ]
    for root in args.runs.split(","):
        for algo in args.algos.split(","):
            paths = [
                RunPaths.of(job_dir(root, args.system, algo, seed)).policy
                for seed in range(args.seeds)
            ]
            values = [spread(p) for p in paths if p.is_file()]
            if not values:
                continue
            lines.append(
                f"| {Path(root).name} | {args.system} | {algo} | {len(values)} | "
                f"{np.median(values):.2f} ({np.min(values):.2f}–{np.max(values):.2f}) |"
            )
    publish(Path(args.out), lines, machine_info(" ".join(["python", *sys.argv])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
