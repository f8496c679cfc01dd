"""Does the certificate hold on the loop the plant runs? Eq. (3) with and without the clip to U.

    python benchmarks/applied_certificate.py --systems neurallander,quadrotor --seeds 10
        [--fit-steps 1000 --fit-seeds 3] [--runs benchmarks/runs/contraction,...] [--report-only]

C_M of Eq. (3), as the CMG loss and ``cac certify`` take it, is the smooth loop's: the policy's
unclipped u and its gain K = ∂u/∂x. The simulator clips every command to U, so where an input
saturates the plant applies a constant and no gain at all. For each finished run under each
``--runs`` root (``runs/SYSTEM/ALGO/seedS``), on 1 024 states the policy visits on the test
bank (seed = the run's seed), true model:

- the fraction of states where some input saturates (every method; each input's in the JSON),
  and where some input u lies within 1% of U's half-width of a bound (a policy with
  ``ppo.bound_mean`` stays inside U, but can press on a bound with almost no gain);
- with a run's own ``metric.pt`` (CAC), C_M ≺ 0 at the run's λ on the smooth loop and on the
  applied one (u clipped to U, K's rows zero for saturated inputs;
  :meth:`cac.certificates.ccm.ClosedLoop.applied`);
- with ``--fit-steps``, for seeds below ``--fit-seeds``: a fresh deterministic metric fitted
  under the true model to the frozen policy's *applied* loop (``cac certify --fit-loop
  applied``: 8 192 visited validation-bank states, drawn with the run's seed), then C_M ≺ 0 on
  the applied loop at the test states: does any metric certify what the plant runs?

Per root, system and method: the median (min–max) over seeds. Cells are cached in the JSON (an
interrupted run resumes); writes ``benchmarks/results/applied_certificate.{md,json}``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cac.experiments.sweep import job_dir
from cac.runtime import cached_cells, publish, run_table_parser

TEST_STATES = 1024
METHODS = ("cac", "ppo", "cac-fixed-metric")


def near_bound(system: Any, u: torch.Tensor, margin: float = 0.01) -> torch.Tensor:
    """(N, m) bool: u within ``margin`` of U's half-width of a bound, or beyond it."""
    centre = (system.u_max + system.u_min).float() / 2
    half = (system.u_max - system.u_min).float() / 2
    return (u - centre).abs() >= (1 - margin) * half


def run_cell(root: Path, system: str, algo: str, seed: int, fit_steps: int) -> dict[str, Any]:
    """One finished run's figures (see the module docstring); ``fit_steps`` 0: no fit."""
    from cac.algos.config import TrainConfig, from_dict
    from cac.certificates.fit import MetricFitConfig, fresh_metric
    from cac.certificates.metric import MetricGenerator, load_metric
    from cac.certificates.statistics import condition_stats
    from cac.experiments.certify import (
        FIT_STATES,
        fit_to_controller,
        load_feedback_policy,
        trajectory_states,
    )
    from cac.rundir import RunPaths
    from cac.sim.step_rule import clip_control
    from cac.systems import make_system

    run = RunPaths.of(job_dir(root, system, algo, seed))
    config = from_dict(TrainConfig, json.loads(run.config.read_text()))
    lam = config.cac.ccm.lam
    true = make_system(system)
    policy = load_feedback_policy(run.policy)
    states = trajectory_states(true, policy, TEST_STATES, seed)
    x, x_ref, u_ref, t = (field.float() for field in states)
    with torch.no_grad():
        u = u_ref + policy.mean(x, x_ref, u_ref, t)
    clipped = clip_control(true, u)
    summary = json.loads(run.summary.read_text())
    cell: dict[str, Any] = {
        "seed": seed,
        "lam": lam,
        "test_mauc": summary["mauc_mean"],
        "fit_steps": fit_steps,
        "saturated": float((clipped != u).any(-1).float().mean()),
        "saturated_per_input": (clipped != u).float().mean(0).tolist(),
        "near_bound": float(near_bound(true, u).any(-1).float().mean()),
    }

    def certified(cmg: MetricGenerator) -> dict[str, float]:
        stats = condition_stats(true, cmg, states, policy.mean, lam)
        return {
            "smooth": stats["C_M_negative_fraction"],
            "applied": stats["C_M_applied_negative_fraction"],
        }

    if run.metric.is_file():
        cell["cotrained"] = certified(load_metric(run.metric))
    if fit_steps > 0:
        cmg = fresh_metric(true, seed)
        fit = fit_to_controller(
            true,
            true,
            cmg,
            policy,
            lam,
            MetricFitConfig(steps=fit_steps, loop="applied"),
            FIT_STATES,
            seed,
        )
        cell["fit_applied"] = {"fit_fraction_after": fit.fraction_after, **certified(cmg)}
    return cell


def summarise(cells: dict[str, Any], keys: list[str]) -> list[str]:
    """The Markdown table: per root, system and method, the median (min–max) over its seeds."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for key in keys:
        if key in cells:
            groups.setdefault(key.rsplit("/", 1)[0], []).append(cells[key])

    def spread(values: list[float], digits: str = ".0%") -> str:
        if not values:
            return "–"
        return f"{np.median(values):{digits}} ({np.min(values):{digits}}–{np.max(values):{digits}})"

    def figure(got: list[dict[str, Any]], kind: str, name: str) -> str:
        return spread([c[kind][name] for c in got if kind in c])

    lines = [
        "| runs | system | method | seeds | test MAUC | states with a saturated input | "
        "with an input within 1% of a bound | co-trained metric: C_M≺0 smooth / applied | "
        "fresh metric fitted to the applied loop: C_M≺0 applied (seeds) |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for group, got in groups.items():
        root, system, algo = group.split("/")
        fitted = [c for c in got if "fit_applied" in c]
        lines.append(
            f"| {root} | {system} | {algo} | {len(got)} "
            f"| {spread([c['test_mauc'] for c in got], '.3f')} "
            f"| {spread([c['saturated'] for c in got])} "
            f"| {spread([c['near_bound'] for c in got if 'near_bound' in c])} "
            f"| {figure(got, 'cotrained', 'smooth')} / {figure(got, 'cotrained', 'applied')} "
            f"| {figure(fitted, 'fit_applied', 'applied')} ({len(fitted)}) |"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = run_table_parser(
        __doc__,
        methods=METHODS,
        seeds=10,
        runs="benchmarks/runs/contraction",
        out="benchmarks/results/applied_certificate",
    )
    parser.add_argument("--fit-steps", type=int, default=0)
    parser.add_argument("--fit-seeds", type=int, default=3)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    roots = {Path(r).name: Path(r) for r in args.runs.split(",")}
    keys = [
        f"{name}/{system}/{algo}/{seed}"
        for name in roots
        for system in args.systems.split(",")
        for algo in args.algos.split(",")
        for seed in range(args.seeds)
    ]

    def steps_for(seed: int) -> int:
        return args.fit_steps if seed < args.fit_seeds else 0

    def finished(key: str) -> bool:
        name, system, algo, seed = key.split("/")
        return (job_dir(roots[name], system, algo, int(seed)) / "summary.json").is_file()

    command = " ".join(["python", *sys.argv])

    def compute(key: str) -> dict[str, Any]:
        name, system, algo, seed = key.split("/")
        cell = run_cell(roots[name], system, algo, int(seed), steps_for(int(seed)))
        return {**cell, "command": command}

    data = cached_cells(
        out.with_suffix(".json"),
        [] if args.report_only else [k for k in keys if finished(k)],
        compute,
        command,
        stale=lambda cell: cell["fit_steps"] < steps_for(cell["seed"]),
    )
    shown = [data["cells"][k] for k in keys if k in data["cells"]]
    commands = sorted({c.get("command", "?") for c in shown})
    lines = [
        "# Issue 12: the certificate of the loop the plant runs (the control clipped to U)",
        "",
        "Commands that computed these cells: "
        + "; ".join(f"`{c}`" for c in commands)
        + " (see the script's docstring for the protocol). On 1 024 states each policy visits "
        "on the test bank, true model: median (min–max) over seeds. *Smooth*: Eq. (3) with "
        "the policy's unclipped u and gain, as the CMG loss takes it. *Applied*: u clipped to "
        "U and no gain on a saturated input, as the plant runs it.",
        "",
        *summarise(data["cells"], keys),
    ]
    publish(out.with_suffix(".md"), lines, data.get("machine", {}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
