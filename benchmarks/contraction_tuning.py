"""Choose issue 12's defaults on the validation bank: the same effort for CAC, PPO and the
fixed-metric control (SPEC §13.1–§13.2).

    python benchmarks/contraction_tuning.py [--systems car,turtlebot] [--seeds 2] [--workers 2]

Every method gets the same number of configurations, each trained with the ``quick`` preset
and the same seeds through one resumable sweep (``benchmarks/runs/tuning/CONFIG/``): rerun the
same command to continue or to add seeds. The table ranks configurations by **validation-bank**
MAUC only (``summary.json``'s ``validation_mauc``: the best checkpoint's score on the
validation bank); the test bank is not read, so choosing on this table does not tune on it.
Writes ``benchmarks/results/contraction_tuning.{md,json}``.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from cac.eval.metrics import mean_ci95
from cac.experiments.sweep import Job, plan, run_sweep
from cac.rundir import RunPaths
from cac.runtime import machine_info, write_report

SCALE_FREE = {
    "cac.reward_metric": "normalised",
    "cac.cmg_sampling": "shuffle",
    "cac.cmg_steps": 16,
    "cac.cmg_warmup_steps": 500,
    "cac.ccm.pd_form": "max",
    "cac.ccm.w2_squared": True,
}
"""SPEC §13.1's changes together: a trace-normalised metric in the reward, a CMG trained over the
whole rollout (16 × 1024 states a phase in the quick preset) after a warm-up, the eigenvalue
form of L_PD and a squared ‖C_W2‖."""

CONFIGS: dict[str, tuple[str, dict[str, Any]]] = {
    "cac-first-round": ("cac", {}),
    "cac-scale-free": ("cac", SCALE_FREE),
    "cac-scale-free-distance": ("cac", {**SCALE_FREE, "cac.reward_form": "distance"}),
    "fixed-s5": ("cac-fixed-metric", {}),
    "fixed-s5-distance": ("cac-fixed-metric", {"cac.reward_form": "distance"}),
    "fixed-s20": ("cac-fixed-metric", {"cac.metric_scale": 20.0}),
    "ppo-default": ("ppo", {}),
    "ppo-lr1e-3": ("ppo", {"ppo.lr_actor": 1e-3}),
    "ppo-std0.1": ("ppo", {"ppo.init_std": 0.1}),
}
"""Configuration name → (sweep method, overrides): three for each method."""


def finished(job: Job) -> dict[str, Any]:
    """A job's sweep record from its run directory: its summary if it has finished."""
    summary = RunPaths.of(job.out).summary
    if not summary.is_file():
        return {**asdict(job), "status": "failed"}
    return {**asdict(job), "status": "done", "summary": json.loads(summary.read_text())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--systems", default="car,turtlebot")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default="benchmarks/runs/tuning")
    parser.add_argument("--results", default="benchmarks/results")
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="tabulate the runs that have finished, train nothing (the sweep resumes later)",
    )
    args = parser.parse_args(argv)
    systems = [s for s in args.systems.split(",") if s]
    root = Path(args.out)
    jobs = []
    for name, (method, overrides) in CONFIGS.items():
        jobs += plan(systems, [method], range(args.seeds), "quick", root / name, overrides)
    if args.report_only:
        results = [finished(job) for job in jobs]
    else:
        results = run_sweep(jobs, root, workers=args.workers)
    rows = []
    for name, (method, overrides) in CONFIGS.items():
        for system in systems:
            done = [
                r
                for r in results
                if r["out"].startswith(str(root / name) + "/")
                and r["system"] == system
                and r["status"] != "failed"
            ]
            scores = np.array([r["summary"]["validation_mauc"] for r in done])
            mean, half = mean_ci95(scores) if scores.size else (None, None)
            rows.append(
                {
                    "config": name,
                    "method": method,
                    "system": system,
                    "seeds": int(scores.size),
                    "validation_mauc": mean,
                    "ci95": half,
                    "overrides": overrides,
                    "wall_seconds": float(np.mean([r["summary"]["wall_seconds"] for r in done]))
                    if done
                    else None,
                }
            )
    table = [
        "Validation-bank MAUC (mean ± 1.96·s/√n over seeds; lower is better), quick preset.",
        "",
        "| system | config | method | seeds | validation MAUC | wall (s) |",
        "|---|---|---|---:|---:|---:|",
    ]

    def rank(row: dict[str, Any]) -> tuple[str, str, float]:
        score = row["validation_mauc"]
        return row["system"], row["method"], float("inf") if score is None else score

    for row in sorted(rows, key=rank):
        ci = f" ± {row['ci95']:.3f}" if row["ci95"] is not None else ""
        score = "–" if row["validation_mauc"] is None else f"{row['validation_mauc']:.3f}{ci}"
        wall = f"{row['wall_seconds']:.0f}" if row["wall_seconds"] is not None else "–"
        table.append(
            f"| {row['system']} | {row['config']} | {row['method']} | {row['seeds']} | "
            f"{score} | {wall} |"
        )
    table += ["", "Configurations:", ""]
    for name, (method, overrides) in CONFIGS.items():
        table.append(f"- `{name}`: {method}, {json.dumps(overrides) if overrides else 'defaults'}")
    given = sys.argv[1:] if argv is None else argv
    command = " ".join(["python benchmarks/contraction_tuning.py", *given])
    write_report(
        Path(args.results),
        "contraction_tuning",
        "Issue 12: configurations chosen on the validation bank",
        table,
        machine_info(command.strip()),
        rows,
    )
    print("\n".join(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
