"""Validation MAUC of the current policy against PPO updates, for groups of runs, finished or not.

    python benchmarks/validation_curve.py \\
        --runs "PPO=benchmarks/runs/paper-turtlebot/runs/turtlebot/ppo" \\
        --runs "CAC=benchmarks/runs/paper-turtlebot-cac/runs/turtlebot/cac" \\
        --iterations 100,500,1000,1500 --seeds 0,1,2 --out benchmarks/results --stem curve

Each ``LABEL=DIR`` names a folder whose ``seedK/`` subfolders are run directories (``cac train
--seeds``, ``cac sweep``). For every listed PPO update (``iteration`` of ``metrics.csv``; the
validation bank is scored every ``eval_every`` updates) the table gives the mean and 95% CI over
the group's seeds of the validation MAUC logged there, and for finished runs the test MAUC of
``summary.json``. A run still training contributes the updates it has logged. Comparing at the
same update, not the same env-step, puts methods that spend part of the budget on a model's data
(CAC) level with those that do not. Writes ``OUT/STEM.md`` and ``OUT/STEM.json``.
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from pathlib import Path
from typing import Any

import pandas as pd

from cac.eval.metrics import mean_ci95
from cac.rundir import RunPaths, read_json
from cac.runtime import labelled_path, machine_info, write_report


def _cell(values: list[float]) -> str:
    if not values:
        return "–"
    mean, half = mean_ci95(values)
    return f"{mean:.2f}" + (f" ± {half:.2f}" if half is not None else "")


def group_curve(folder: Path, seeds: list[int], iterations: list[int]) -> dict[str, Any]:
    """Per listed update, the validation MAUC of each seed that logged it; the test MAUCs."""
    at: dict[int, list[float]] = {it: [] for it in iterations}
    tests: list[float] = []
    for seed in seeds:
        run = RunPaths.of(folder / f"seed{seed}")
        if not run.metrics.is_file():
            raise FileNotFoundError(f"{run.root} holds no metrics.csv")
        rows = pd.read_csv(run.metrics).dropna(subset=["validation_mauc"])
        logged = dict(zip(rows["iteration"], rows["validation_mauc"], strict=True))
        for it in iterations:
            if it in logged and math.isfinite(logged[it]):
                at[it].append(float(logged[it]))
        if run.summary.is_file():
            tests.append(float(read_json(run.summary)["mauc_mean"]))
    return {"validation": {str(k): v for k, v in at.items()}, "test": tests}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--runs", action="append", required=True, type=labelled_path, metavar="LABEL=DIR"
    )
    parser.add_argument("--iterations", required=True, help="PPO updates, comma-separated")
    parser.add_argument("--seeds", default="0,1,2", help="seeds, comma-separated")
    parser.add_argument("--title", default="Validation MAUC against PPO updates")
    parser.add_argument("--out", default="benchmarks/results", help="folder of OUT/STEM.md")
    parser.add_argument("--stem", required=True, help="file name of the .md and .json")
    args = parser.parse_args(argv)
    try:
        iterations = [int(v) for v in args.iterations.split(",")]
        seeds = [int(v) for v in args.seeds.split(",")]
    except ValueError:
        parser.error("--iterations and --seeds take integers separated by commas")
    groups: dict[str, dict[str, Any]] = {}
    for label, folder in args.runs:
        groups[label] = group_curve(folder, seeds, iterations)
    table = [
        f"Validation MAUC (mean ± 95% CI over seeds {args.seeds}) at each PPO update; test MAUC"
        " of the finished runs.",
        "",
        "| runs | " + " | ".join(f"{it}" for it in iterations) + " | test MAUC |",
        "|---|" + "---:|" * (len(iterations) + 1),
    ]
    for label, curve in groups.items():
        cells = [_cell(curve["validation"][str(it)]) for it in iterations]
        table.append(f"| {label} | " + " | ".join(cells) + f" | {_cell(curve['test'])} |")
    command = shlex.join(["python", "benchmarks/validation_curve.py", *sys.argv[1:]])
    rows = [{"label": label, **curve} for label, curve in groups.items()]
    print(write_report(Path(args.out), args.stem, args.title, table, machine_info(command), rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
