"""What the learned model's error costs CAC: the same CAC given the true system's f and B.

    python benchmarks/true_model.py --systems pvtol --seeds 3 [--report-only]

Trains (resumably, ``benchmarks/runs/true-model/``) CAC of the ``quick`` preset with
``cac.true_model``: the CMG, its certificate and the actor's certificate penalty see the true
dynamics and no model is fitted. Each seed is paired with the same seed of issue 12's CAC
(``benchmarks/runs/contraction/``, the learned model, which must have finished) and given its
number of PPO updates: ``total_steps`` is that run's updates × the steps of one update, so the
steps the learned run spent on the model's data are not spent on rollouts instead. Per pair:
test MAUC, and
the certificate of ``cac certify`` on 1 024 states the policy visited on the test bank, under
the true model, at the run's λ (the same states and seed as ``contraction.py``). Writes
``benchmarks/results/true_model.{md,json}``.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from cac.eval.metrics import mean_ci95, paired_t_ci95
from cac.experiments.sweep import Job, check_existing, finished_record, job_dir, plan, run_sweep
from cac.rundir import RunPaths
from cac.runtime import machine_info, write_report

STATES = 1024
KEYS = ("C_M_negative_fraction", "C_M_attainable_fraction", "closed_loop_contracting_fraction")


def certificate(out: str, system: str, seed: int) -> dict[str, float]:
    """The visited-state certificate fractions of a finished CAC run, true model."""
    from cac.algos.config import TrainConfig, from_dict
    from cac.algos.fit_dynamics import load_dynamics
    from cac.certificates.metric import load_metric
    from cac.experiments.certify import certify
    from cac.models.policy import load_policy
    from cac.systems import make_system

    run = RunPaths.of(out)
    config = from_dict(TrainConfig, json.loads(run.config.read_text()))
    true = make_system(system)
    model = load_dynamics(run.dynamics) if run.dynamics.is_dir() else true
    report = certify(
        model,
        true,
        load_metric(run.metric),
        load_policy(run.policy),
        config.cac.ccm.lam,
        STATES,
        seed=seed,
    )
    return {key: float(report["trajectory"]["true"][key]) for key in KEYS}


def matched(learned: Job, out: str) -> Job:
    """The true-model job of ``learned``'s seed, with as many PPO updates as that run made."""
    record = finished_record(learned)
    if record["status"] != "done":
        raise SystemExit(f"{learned.out} has not finished: its update count sets the budget")
    updates = record["summary"]["updates"]
    steps = updates * learned.config().steps_per_update
    overrides = {"cac.true_model": True, "total_steps": steps}
    return replace(
        learned, out=str(job_dir(out, learned.system, "cac", learned.seed)), overrides=overrides
    )


def paired(a: list[float], b: list[float], higher_is_better: bool = False) -> str:
    """Mean of a − b with its 95% t interval over the pairs, and how often a is the better."""
    mean, half = paired_t_ci95(a, b)
    better = sum((x > y) if higher_is_better else (x < y) for x, y in zip(a, b, strict=True))
    interval = "" if half is None else f" ± {half:.3f}"
    return f"{mean:+.3f}{interval} (the true model's better on {better}/{len(a)})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--systems", default="pvtol")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--out", default="benchmarks/runs/true-model")
    parser.add_argument("--together", type=int, default=None, help="seeds in one process")
    parser.add_argument("--learned", default="benchmarks/runs/contraction")
    parser.add_argument("--results", default="benchmarks/results")
    parser.add_argument("--report-only", action="store_true", help="tabulate finished runs only")
    args = parser.parse_args(argv)
    systems, seeds = args.systems.split(","), range(args.seeds)
    learned = plan(systems, ["cac"], seeds, "quick", args.learned)
    check_existing(learned)
    oracle = [matched(job, args.out) for job in learned]
    if args.report_only:
        check_existing(oracle)
    else:
        run_sweep(oracle, args.out, workers=args.workers, together=args.together)
    # Read back in the plan's order (the sweep reports its jobs as they finish).
    results = [finished_record(j) for j in oracle]
    lines = [
        "| system | model | seeds | test MAUC | C_M ≺ 0 (true) | some K gives C_M ≺ 0 (true) "
        "| closed loop contracts (true) |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    rows: list[dict[str, Any]] = []
    notes: list[str] = []
    for system in systems:
        pairs = [
            (r, finished_record(j))
            for r, j in zip(results, learned, strict=True)
            if r["system"] == system and r["status"] == "done"
        ]
        assert all(o["seed"] == lr["seed"] for o, lr in pairs)
        if not pairs:
            continue
        cells = {}
        for model, records in (
            ("true", [o for o, _ in pairs]),
            ("learned", [lr for _, lr in pairs]),
        ):
            mauc = [r["summary"]["mauc_mean"] for r in records]
            certs = [certificate(r["out"], system, r["seed"]) for r in records]
            cells[model] = {"mauc": mauc, "certs": certs}
            mean, half = mean_ci95(mauc)
            medians = {k: float(np.median([c[k] for c in certs])) for k in KEYS}
            rows.append(
                {
                    "system": system,
                    "model": model,
                    "seeds": [r["seed"] for r in records],
                    "mauc": mauc,
                    "mauc_mean": mean,
                    "mauc_ci95": half,
                    "certificates": certs,
                    **{f"median_{k}": v for k, v in medians.items()},
                }
            )
            lines.append(
                f"| {system} | {model} | {len(records)} | {mean:.3f} ± {half or 0:.3f} | "
                + " | ".join(f"{100 * medians[k]:.0f}%" for k in KEYS)
                + " |"
            )
        true_c = [c["C_M_negative_fraction"] for c in cells["true"]["certs"]]
        learned_c = [c["C_M_negative_fraction"] for c in cells["learned"]["certs"]]
        notes += [
            f"- {system}, paired by seed, true model − learned model: test MAUC "
            f"{paired(cells['true']['mauc'], cells['learned']['mauc'])}; C_M ≺ 0 (true) "
            f"{paired(true_c, learned_c, higher_is_better=True)}; per seed "
            + ", ".join(
                f"seed {o['seed']}: {100 * a:.0f}% vs {100 * b:.0f}%"
                for (o, _), a, b in zip(pairs, true_c, learned_c, strict=True)
            )
            + ".",
        ]
    lines += ["", *notes]
    given = sys.argv[1:] if argv is None else argv
    write_report(
        Path(args.results),
        "true_model",
        "CAC with the true dynamics against CAC with the learned model (quick preset)",
        lines,
        machine_info(" ".join(["python benchmarks/true_model.py", *given])),
        rows,
    )
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
