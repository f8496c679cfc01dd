"""Does CAC's closed loop contract faster than PPO's? The contraction each policy realises.

    python benchmarks/realised_contraction.py --systems pvtol,car --seeds 10 [--report-only]

For each finished run of issue 12's table (``benchmarks/runs/contraction/``), the policy's
whole episodes on 100 test-bank references (the first initial error of each) are rolled out on
the true system, and the simulator's step is linearised along them (Euler, K zero where the
control saturates, rows zero where the clip to X holds a coordinate;
:func:`cac.certificates.statistics.realised_contraction`): per episode, the realised rate
−ln σ_max(Φ_T) / (T·dt), Euclidean, so every method is measured without a metric, and for CAC
also in its co-trained metric. Per run: the median over episodes and the fraction of episodes
at the run's λ or faster; then the mean ± 95% CI over seeds, and CAC's paired difference. A
run that does not exist is skipped.
Cells are cached in the JSON (an interrupted run resumes); writes
``benchmarks/results/realised_contraction.{md,json}``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cac.eval.metrics import mean_ci95
from cac.experiments.sweep import job_dir
from cac.runtime import cached_cells, publish, run_table_parser

EPISODES = 100
METHODS = ("cac", "ppo", "cac-fixed-metric", "cac-no-entropy", "cac-identity-penalty")


def run_cell(root: Path, system: str, algo: str, seed: int) -> dict[str, Any]:
    """The realised contraction of one finished run's policy (see the module docstring)."""
    from cac.algos.config import TrainConfig, from_dict
    from cac.certificates.metric import load_metric
    from cac.certificates.statistics import realised_contraction
    from cac.experiments.certify import episode_trajectories, load_feedback_policy
    from cac.rundir import RunPaths
    from cac.systems import make_system

    run = RunPaths.of(job_dir(root, system, algo, seed))
    config = from_dict(TrainConfig, json.loads(run.config.read_text()))
    lam = config.cac.ccm.lam
    true = make_system(system)
    policy = load_feedback_policy(run.policy)
    cmg = load_metric(run.metric) if algo == "cac" else None
    trajectory, steps = episode_trajectories(true, policy, EPISODES)
    report = realised_contraction(true, cmg, trajectory, steps, policy.mean, true.spec.dt, lam)
    summary = json.loads(run.summary.read_text())
    return {"lam": lam, "test_mauc": summary["mauc_mean"], **report}


def summarise(cells: dict[str, Any], systems: list[str], algos: list[str], seeds: int) -> list[str]:
    """Per system and method: the rates' mean ± CI over seeds; CAC's paired differences."""

    def runs(system: str, algo: str) -> list[dict[str, Any]]:
        found = (cells.get(f"{system}/{algo}/{seed}") for seed in range(seeds))
        return [c for c in found if c is not None]

    def interval(values: list[float], digits: str = ".3f") -> str:
        mean, half = mean_ci95(values)
        return f"{mean:{digits}}" + ("" if half is None else f" ± {half:{digits}}")

    lines = [
        "| system | method | seeds | λ | Euclidean rate, median over episodes (1/s) | episodes "
        "at λ or faster, Euclidean | in the co-trained metric: rate / at λ |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    paired: list[str] = []
    for system in systems:
        for algo in algos:
            got = runs(system, algo)
            if not got:
                continue
            rates = [c["euclidean"]["rate_median"] for c in got]
            at_lam = [c["euclidean"]["fraction_at_lam"] for c in got]
            metric = "–"
            if all("metric" in c for c in got):
                metric_rates = [c["metric"]["rate_median"] for c in got]
                metric_at = [c["metric"]["fraction_at_lam"] for c in got]
                metric = f"{interval(metric_rates)} / {np.median(metric_at):.0%}"
            lines.append(
                f"| {system} | {algo} | {len(got)} | {got[0]['lam']:g} | {interval(rates)} "
                f"| {np.median(at_lam):.0%} ({np.min(at_lam):.0%}–{np.max(at_lam):.0%}) "
                f"| {metric} |"
            )
        cac = {seed: cells.get(f"{system}/cac/{seed}") for seed in range(seeds)}
        for other in (a for a in algos if a != "cac"):
            pairs = [
                (c["euclidean"]["rate_median"], o["euclidean"]["rate_median"])
                for seed, c in cac.items()
                if c is not None and (o := cells.get(f"{system}/{other}/{seed}")) is not None
            ]
            if len(pairs) < 2:
                continue
            difference = [a - b for a, b in pairs]
            faster = sum(a > b for a, b in pairs)
            paired.append(
                f"- {system}, CAC − {other}, paired by seed: Euclidean rate "
                f"{interval(difference, '+.3f')} /s (CAC faster on {faster}/{len(pairs)})"
            )
    return [*lines, "", *paired]


def main(argv: list[str] | None = None) -> int:
    parser = run_table_parser(
        __doc__,
        methods=METHODS,
        seeds=10,
        runs="benchmarks/runs/contraction",
        out="benchmarks/results/realised_contraction",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    systems, algos = args.systems.split(","), args.algos.split(",")
    out = Path(args.out)
    keys = [
        f"{system}/{algo}/{seed}"
        for system in systems
        for algo in algos
        for seed in range(args.seeds)
        if (job_dir(args.runs, system, algo, seed) / "summary.json").is_file()
    ]

    def compute(key: str) -> dict[str, Any]:
        system, algo, seed = key.split("/")
        return run_cell(Path(args.runs), system, algo, int(seed))

    data = cached_cells(
        out.with_suffix(".json"),
        [] if args.report_only else keys,
        compute,
        " ".join(["python", *sys.argv]),
    )
    cells: dict[str, Any] = data["cells"]
    lines = [
        "# Issue 12: the contraction each policy realises along whole test-bank episodes",
        "",
        f"Command: `{' '.join(['python', *sys.argv])}` (the protocol is in the script's "
        f"docstring). {EPISODES} episodes a run, one per test-bank reference, true system. "
        "Rate: −ln σ_max(Φ_T) / (T·dt) of the linearised simulator step along the episode, the "
        "median over its episodes; mean ± 95% CI over seeds.",
        "",
        *summarise(cells, systems, algos, args.seeds),
    ]
    publish(out.with_suffix(".md"), lines, data.get("machine", {}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
