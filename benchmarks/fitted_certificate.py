"""Is a policy's closed loop certifiable at all? A metric fitted to each finished policy.

    python benchmarks/fitted_certificate.py --systems pvtol,quadrotor --seeds 3 [--report-only]

For each finished run of issue 12's table (``benchmarks/runs/contraction/``: CAC, PPO and the
fixed metric, seeds 0 … S−1), a fresh deterministic metric is fitted to the frozen policy
(:func:`cac.experiments.certify.fit_to_controller`, ``--steps`` Adam steps) on 8 192 states
the policy visits on the *validation* bank (drawn with the run's seed), under the true model
(every method's policy is asked the same question; its weights drawn from the run's seed) and,
for CAC, also from its co-trained metric under its own learned model (what a user without the
true dynamics can do). Each metric is then certified as ``contraction.py`` certifies CAC's:
C_M ≺ 0 at the run's λ on 1 024 states the policy visits on the *test* bank (seed = the run's
seed), under the true model and, for CAC, the learned one.
Cells are cached in the JSON (an interrupted run resumes); writes
``benchmarks/results/fitted_certificate.{md,json}``.
"""

from __future__ import annotations

import copy
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cac.experiments.sweep import job_dir
from cac.runtime import cached_cells, publish, run_table_parser

FIT_STATES = 8192
TEST_STATES = 1024
METHODS = ("cac", "ppo", "cac-fixed-metric")


def fit_cell(root: Path, system: str, algo: str, seed: int, steps: int) -> dict[str, Any]:
    """The fitted metrics' certificates of one finished run (see the module docstring)."""
    from cac.algos.config import TrainConfig, from_dict
    from cac.algos.fit_dynamics import load_dynamics
    from cac.certificates.fit import MetricFitConfig, fresh_metric
    from cac.certificates.metric import MetricGenerator, load_metric
    from cac.experiments.certify import certify, fit_to_controller, load_feedback_policy
    from cac.rundir import RunPaths
    from cac.systems import make_system

    run = RunPaths.of(job_dir(root, system, algo, seed))
    config = from_dict(TrainConfig, json.loads(run.config.read_text()))
    lam = config.cac.ccm.lam
    true = make_system(system)
    policy = load_feedback_policy(run.policy)
    learned = load_dynamics(run.dynamics) if run.dynamics.is_dir() else None
    fit_config = MetricFitConfig(steps=steps)

    def certified(model: Any, cmg: MetricGenerator) -> dict[str, float]:
        report = certify(model, true, cmg, policy, lam, TEST_STATES, seed=seed)
        visited = report["trajectory"]
        figures = {name: float(visited[name]["C_M_negative_fraction"]) for name in visited}
        return {**figures, "W_span": float(visited["true"]["W_span"])}

    def fitted(model: Any, cmg: MetricGenerator) -> dict[str, Any]:
        start = time.perf_counter()
        fit = fit_to_controller(model, true, cmg, policy, lam, fit_config, FIT_STATES, seed)
        return {
            "fit_fraction_before": fit.fraction_before,
            "fit_fraction_after": fit.fraction_after,
            "fit_seconds": time.perf_counter() - start,
            "test": certified(learned or true, cmg),
        }

    cell: dict[str, Any] = {"lam": lam, "steps": steps}
    cell["fresh_true"] = fitted(true, fresh_metric(true, seed))
    if run.metric.is_file() and algo == "cac":
        cotrained = load_metric(run.metric)
        cell["cotrained"] = {"test": certified(learned or true, cotrained)}
        cell["polished_learned"] = fitted(learned or true, copy.deepcopy(cotrained))
    return cell


def summarise(
    cells: dict[str, Any], systems: list[str], algos: list[str], seeds: int, steps: int
) -> list[str]:
    """The Markdown table: per system and method, the median (min–max) over seeds 0 … seeds−1
    of each metric's C_M ≺ 0 fraction on visited test-bank states (cells fitted ``steps``
    steps), and the median of each metric's W span there."""

    def values(system: str, algo: str, kind: str, figure: str) -> list[float]:
        found = (cells.get(f"{system}/{algo}/{seed}") for seed in range(seeds))
        return [c[kind]["test"][figure] for c in found if c and c["steps"] == steps and kind in c]

    def fraction(system: str, algo: str, kind: str, model: str) -> str:
        got = values(system, algo, kind, model)
        if not got:
            return "–"
        return f"{np.median(got):.0%} ({np.min(got):.0%}–{np.max(got):.0%})"

    def span(system: str, algo: str, kind: str) -> str:
        got = values(system, algo, kind, "W_span")
        return f"{np.median(got):.3g}" if got else "–"

    lines = [
        "| system | method | seeds | co-trained metric, learned / true model | fresh metric "
        "fitted under the true model | co-trained + fit under the learned model, learned / true "
        "| W span: co-trained / fresh / co-trained + fit |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for system in systems:
        for algo in algos:
            count = len(values(system, algo, "fresh_true", "true"))
            if not count:
                continue
            lines.append(
                f"| {system} | {algo} | {count} "
                f"| {fraction(system, algo, 'cotrained', 'learned')} / "
                f"{fraction(system, algo, 'cotrained', 'true')} "
                f"| {fraction(system, algo, 'fresh_true', 'true')} "
                f"| {fraction(system, algo, 'polished_learned', 'learned')} / "
                f"{fraction(system, algo, 'polished_learned', 'true')} "
                f"| {span(system, algo, 'cotrained')} / {span(system, algo, 'fresh_true')} / "
                f"{span(system, algo, 'polished_learned')} |"
            )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = run_table_parser(
        __doc__,
        methods=METHODS,
        seeds=3,
        runs="benchmarks/runs/contraction",
        out="benchmarks/results/fitted_certificate",
    )
    parser.add_argument("--steps", type=int, default=1000)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    systems, algos = args.systems.split(","), args.algos.split(",")
    out = Path(args.out)
    keys = [f"{sy}/{al}/{se}" for sy in systems for al in algos for se in range(args.seeds)]

    def compute(key: str) -> dict[str, Any]:
        system, algo, seed = key.split("/")
        return fit_cell(Path(args.runs), system, algo, int(seed), args.steps)

    data = cached_cells(
        out.with_suffix(".json"),
        [] if args.report_only else keys,
        compute,
        " ".join(["python", *sys.argv]),
        stale=lambda cell: cell["steps"] != args.steps,
    )
    cells: dict[str, Any] = data["cells"]
    lines = [
        "# Issue 12: is the closed loop certifiable? A metric fitted to each finished policy",
        "",
        f"Command: `{' '.join(['python', *sys.argv])}` (see the script's docstring for the "
        "protocol). C_M ≺ 0 on 1 024 states each policy visits on the test bank, at the run's "
        "λ: median (min–max) over seeds. *Co-trained*: CAC's own `metric.pt`. *Fresh*: a "
        f"new metric, {args.steps} Adam steps on 8 192 states the frozen policy visits on the "
        "validation bank, under the true model. *Co-trained + fit*: CAC's metric trained "
        "further the same way, under its learned model.",
        "",
        *summarise(cells, systems, algos, args.seeds, args.steps),
    ]
    publish(out.with_suffix(".md"), lines, data.get("machine", {}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
