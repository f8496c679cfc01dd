"""Where the episodes end: the final normalised error of CAC, the fixed metric and PPO, by seed.

    python benchmarks/final_error.py --runs benchmarks/runs/contraction \\
        --out benchmarks/results/final_error_quick
    python benchmarks/final_error.py --systems car,pvtol \\
        --runs benchmarks/runs/paper,benchmarks/runs/paper-pvtol-cac,benchmarks/runs/paper-pvtol \\
        --out benchmarks/results/final_error_paper

The test MAUC is the area under the normalised error ‖x − x*‖ / ‖x₀ − x*₀‖ over the episode, so
the early, large errors weigh most in it. This reads, for every finished run, the error at each
test-bank episode's last step (``test/episodes.csv``'s ``final_norm_error``, the mean over the
1 000 episodes) beside its test MAUC (``summary.json``), and gives per system the mean ± 95% CI
over seeds and the differences paired by seed, CAC minus each other method, with their 95% t
intervals. ``--runs`` takes sweep roots (``runs/SYSTEM/ALGO/seedS`` under each); a run is read
from the first root where it has finished, and the runs of one system must share a preset and
a budget. A system some of whose seeds have not finished is left out, and named. Writes
``OUT.{md,json}``.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from cac.eval.metrics import mean_ci95, paired_t_ci95
from cac.experiments.sweep import job_dir
from cac.io import write_json
from cac.rundir import RunPaths
from cac.runs import load_run_config
from cac.runtime import machine_info, publish, run_table_parser

METHODS = ("cac", "cac-fixed-metric", "ppo")


def run_values(roots: list[Path], system: str, algo: str, seed: int) -> dict[str, Any] | None:
    """The final error and the test MAUC of a finished run, from the first root holding it."""
    for root in roots:
        run = RunPaths.of(job_dir(root, system, algo, seed))
        episodes = run.evaluation("test") / "episodes.csv"
        if run.summary.is_file() and episodes.is_file():
            with episodes.open(newline="") as f:
                final = [float(row["final_norm_error"]) for row in csv.DictReader(f)]
            mauc = json.loads(run.summary.read_text())["mauc_mean"]
            config = load_run_config(run.root)
            return {
                "root": str(root),
                "budget": f"{config.preset}, {config.total_steps:,} steps",
                "final": float(np.mean(final)),
                "mauc": float(mauc),
            }
    return None


def paired(a: list[float], b: list[float]) -> str:
    """Mean of a − b ± its 95% t interval over the pairs, and how often a is lower."""
    mean, half = paired_t_ci95(a, b)
    lower = sum(x < y for x, y in zip(a, b, strict=True))
    return f"{mean:+.3f}" + ("" if half is None else f" ± {half:.3f}") + f" ({lower}/{len(a)})"


def main(argv: list[str] | None = None) -> int:
    parser = run_table_parser(
        __doc__,
        methods=METHODS,
        seeds=10,
        runs="benchmarks/runs/contraction",
        out="benchmarks/results/final_error_quick",
    )
    args = parser.parse_args(argv)
    roots = [Path(r) for r in args.runs.split(",")]
    algos = args.algos.split(",")
    if algos[0] != "cac":
        raise SystemExit("--algos must start with cac, the method the others are paired with")
    cells: dict[str, dict[str, list[dict[str, Any]]]] = {}
    missing: list[str] = []
    for system in args.systems.split(","):
        for algo in algos:
            found = [run_values(roots, system, algo, seed) for seed in range(args.seeds)]
            if any(v is None for v in found):
                missing.append(system)
                break
            cells.setdefault(system, {})[algo] = [v for v in found if v is not None]
        else:
            budgets = {v["budget"] for runs in cells[system].values() for v in runs}
            if len(budgets) > 1:
                raise SystemExit(f"{system}: runs of different budgets ({'; '.join(budgets)})")
    cells = {system: by_algo for system, by_algo in cells.items() if system not in missing}

    def interval(values: list[float]) -> str:
        mean, half = mean_ci95(values)
        return f"{mean:.3f}" + ("" if half is None else f" ± {half:.3f}")

    others = algos[1:]
    lines = [
        f"Final normalised error at the episodes' last step (mean over the 1 000 test-bank "
        f"episodes of a run; mean ± 95% CI over seeds 0–{args.seeds - 1}); CAC minus each "
        "other method paired by seed, mean ± 95% t interval (CAC lower on k of n seeds), for "
        "the final error and for the test MAUC. A system appears where every method has all "
        "its seeds finished" + (f"; left out: {', '.join(missing)}." if missing else "."),
        "",
        "| system | "
        + " | ".join(f"{a}: final" for a in algos)
        + " | "
        + " | ".join(f"CAC − {o}: final | CAC − {o}: MAUC" for o in others)
        + " |",
        "|---|" + "---:|" * (len(algos) + 2 * len(others)),
    ]
    for system, by_algo in cells.items():
        cac = by_algo["cac"]
        finals = [interval([v["final"] for v in by_algo[a]]) for a in algos]
        diffs = [
            f"{paired([v['final'] for v in cac], [v['final'] for v in by_algo[o]])} | "
            f"{paired([v['mauc'] for v in cac], [v['mauc'] for v in by_algo[o]])}"
            for o in others
        ]
        lines.append(f"| {system} | " + " | ".join(finals) + " | " + " | ".join(diffs) + " |")
    given = sys.argv[1:] if argv is None else argv
    machine = machine_info(" ".join(["python benchmarks/final_error.py", *given]))
    title = "# Where the episodes end: final normalised error by method, paired by seed"
    out = Path(args.out)
    publish(out.with_suffix(".md"), [title, "", *lines], machine)
    write_json(out.with_suffix(".json"), {"machine": machine, "cells": cells})
    return 0


if __name__ == "__main__":
    sys.exit(main())
