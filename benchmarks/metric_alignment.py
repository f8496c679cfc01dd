"""Is the reward's metric weak where the policy's closed loop contracts least?

    python benchmarks/metric_alignment.py \\
        --latest "CAC=benchmarks/runs/paper-turtlebot-cac/runs/turtlebot/cac" \\
        --best "CAC, selected=benchmarks/runs/paper-turtlebot-cac/runs/turtlebot/cac" \\
        --seeds 0,1,2 --out benchmarks/results --stem metric_alignment

Each ``LABEL=DIR`` names a folder whose ``seedK/`` subfolders are CAC run directories (the last
``=`` splits). A ``--latest`` group is read from each run's ``checkpoint.pt`` (the policy and
CMG of its last update, for a run still training), a ``--best`` group from ``policy.pt`` and
``metric.pt`` (the selected checkpoint). The repository keeps no ``checkpoint.pt`` of a
finished run (``.gitignore``); ``--latest`` on one needs it trained again by its command.
The policy's mean is rolled out on the **validation** bank and, on 2 048 states it visited
(true model):

- MAUC: its validation MAUC;
- q: how much the reward's metric M̄ (``CACAlgorithm.reward_metric``: trace n·s, blended as
  configured) weighs the tracking error left there, δxᵀM̄δx / (s·‖δx‖²), weighted by ‖δx‖²
  (1 for the fixed metric s·I; below 1, the error lies where M̄ is weak);
- cond: the median condition number λ_max / λ_min of M̄;
- the reward of those states under M̄ and under s·I (Eq. 10 in the run's reward form);
- the closed loop's rate along each unit eigenvector v of M̄ (weakest first),
  vᵀ(A + BK)v, with A = ∂(f + Bu)/∂x and K = ∂u/∂x of the policy, median over states
  (negative: the error contracts along v; where Ṁ is small, the certificate asks for about
  −λ or faster along the eigenvectors of M);
- weakest is slowest: the fraction of states where the closed loop contracts least (of all n
  eigenvectors) along M̄'s weakest.

Per label the table gives the mean over seeds; the JSON holds each seed's figures. Writes
``OUT/STEM.md`` and ``OUT/STEM.json``. A run whose reward samples its metric
(``cac.metric_sample = "phase"``) is refused: the sampled field is not saved with a run.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import Any, cast

import torch

from cac.algos.cac import CACAlgorithm
from cac.algos.config import TrainConfig, from_dict
from cac.algos.loop import load_checkpoint
from cac.algos.registry import algorithm_class
from cac.certificates.ccm import closed_loop
from cac.certificates.metric import load_metric
from cac.checkpoints import load_payload
from cac.eval.banks import make_bank
from cac.eval.harness import evaluate, visited_states
from cac.models.policy import PolicyController, load_policy
from cac.rundir import RunPaths
from cac.runs import load_run_config
from cac.runtime import labelled_path, machine_info, write_report
from cac.sim.rewards import metric_reward_from
from cac.systems import make_system

STATES = 2048
"""Visited validation states every figure is taken on."""


def load_cac(run: RunPaths, state: str) -> tuple[CACAlgorithm, int]:
    """The run's CAC algorithm holding its latest (checkpoint) or selected (best) policy and
    CMG, and the PPO update they are of."""
    if state == "latest":
        payload = load_checkpoint(run.checkpoint)
        config = from_dict(TrainConfig, payload["config"])
    else:
        config = load_run_config(run.root)
    if config.algo != "cac":
        raise ValueError(f"{run.root} is a {config.algo} run; this measures CAC runs")
    if config.cac.metric_sample != "mean":
        raise ValueError(f"{run.root} samples its reward's metric; only the CMG's mean is saved")
    system = make_system(config.system)
    # Nothing here draws from them; the algorithm's constructor needs its streams.
    generators = {k: torch.Generator().manual_seed(0) for k in ("actions", "ppo", "cmg")}
    algo = cast(CACAlgorithm, algorithm_class("cac")(config, system, generators))
    if state == "latest":
        algo.load_state_dict(payload)
        return algo, int(payload["run"]["iteration"])
    algo.policy.load_state_dict(load_policy(run.policy).state_dict())
    algo.cmg.load_state_dict(load_metric(run.metric).state_dict())
    return algo, int(load_payload(run.policy, "cac-policy", "policy")["extra"]["iteration"])


def measure(run: RunPaths, state: str) -> dict[str, Any]:
    """The figures of the module docstring for one run."""
    algo, iteration = load_cac(run, state)
    system, c = algo.system, algo.config.cac
    bank = make_bank(system, "validation")
    result = evaluate(system, PolicyController(algo.policy), bank)
    obs = visited_states(bank, result.rollout, STATES, torch.Generator().manual_seed(0))
    error = system.state_error(obs.x, obs.x_ref)
    M = algo.reward_metric(obs.x)
    fixed = c.metric_scale * torch.eye(system.n, dtype=M.dtype).expand_as(M)
    e2 = (error**2).sum(-1)
    weighted = torch.einsum("ni,nij,nj->n", error, M, error)
    with torch.no_grad():
        loop = closed_loop(system, obs.x, obs.x_ref, obs.u_ref, algo.policy.mean, obs.t)
    closed = loop.A + loop.B @ loop.K
    eigenvalues, V = torch.linalg.eigh(M)
    rate = torch.einsum("nik,nij,njk->nk", V, closed, V)
    form = c.reward_form
    return {
        "run": str(run.root),
        "state": state,
        "iteration": iteration,
        "validation_mauc": result.mauc_mean,
        "q": float(weighted.sum() / (c.metric_scale * e2).sum()),
        "condition": float((eigenvalues[:, -1] / eigenvalues[:, 0]).median()),
        "reward_metric": float(metric_reward_from(error, M, form).mean()),
        "reward_fixed": float(metric_reward_from(error, fixed, form).mean()),
        "rate_along_eigvec": rate.median(0).values.tolist(),
        "weakest_is_slowest": float((rate[:, 0] >= rate.max(-1).values).float().mean()),
        "lam": c.ccm.lam,
    }


def _row(label: str, rows: list[dict[str, Any]]) -> str:
    """One table row: the seeds' mean of each figure."""

    def mean(key: str) -> float:
        return sum(r[key] for r in rows) / len(rows)

    rates = [sum(r["rate_along_eigvec"][k] for r in rows) / len(rows) for k in (0, -1)]
    at = sorted({r["iteration"] for r in rows})
    return (
        f"| {label} | {len(rows)} | {rows[0]['state']} | {', '.join(map(str, at))} | "
        f"{mean('validation_mauc'):.2f} | {mean('q'):.2f} | {mean('condition'):.1f} | "
        f"{mean('reward_metric'):.3f} | "
        f"{mean('reward_fixed'):.3f} | {rates[0]:.2f} | {rates[1]:.2f} | "
        f"{100 * mean('weakest_is_slowest'):.0f}% |"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    for state in ("latest", "best"):
        parser.add_argument(
            f"--{state}", action="append", default=[], type=labelled_path, metavar="LABEL=DIR"
        )
    parser.add_argument("--seeds", default="0,1,2", help="seeds, comma-separated")
    parser.add_argument("--title", default="Where the reward's metric is weak")
    parser.add_argument("--out", default="benchmarks/results", help="folder of OUT/STEM.md")
    parser.add_argument("--stem", required=True, help="file name of the .md and .json")
    args = parser.parse_args(argv)
    if not args.latest and not args.best:
        parser.error("name runs with --latest LABEL=DIR or --best LABEL=DIR")
    try:
        seeds = [int(v) for v in args.seeds.split(",")]
    except ValueError:
        parser.error("--seeds takes integers separated by commas")
    # One thread per process, as for the training runs it is measured beside.
    torch.set_num_threads(1)
    groups: dict[str, list[dict[str, Any]]] = {}
    for state, specs in (("latest", args.latest), ("best", args.best)):
        for label, folder in specs:
            runs = [RunPaths.of(folder / f"seed{s}") for s in seeds]
            groups[label] = [measure(run, state) for run in runs]
    table = [
        f"Mean over seeds {args.seeds}; state: the run's latest checkpoint or its selected one "
        "(best); 2 048 visited validation-bank states, true model.",
        "",
        "| runs | seeds | state | update | validation MAUC | q | cond M̄ | reward (M̄) "
        "| reward (s·I) | rate along weakest v | rate along strongest v | weakest is slowest |",
        "|---|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        *(_row(label, rows) for label, rows in groups.items()),
    ]
    command = shlex.join(["python", "benchmarks/metric_alignment.py", *sys.argv[1:]])
    rows = [{"label": label, **r} for label, group in groups.items() for r in group]
    print(write_report(Path(args.out), args.stem, args.title, table, machine_info(command), rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
