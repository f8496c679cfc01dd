"""Issue 12's headline table: CAC against PPO, the fixed-metric control, CAC without the CMG
entropy and CAC with M = I in its certificate penalty, 10 seeds per system, `quick` preset, on
the test bank.

    python benchmarks/contraction.py --systems car,pvtol,neurallander,quadrotor,turtlebot \\
        --seeds 10 --workers 2 [--report-only]

One resumable sweep (``benchmarks/runs/contraction/``; rerun the same command to continue);
``--set KEY=VALUE`` overrides every job's preset as ``cac sweep --set`` does, and ``--systems``
takes a ``module:Class`` of one's own. For
every finished run: test MAUC (``summary.json``); for the methods with a metric (CAC, its
no-entropy ablation and the identity-penalty ablation, whose CMG trains as CAC's: M = I is only
in its actor's penalty), the certificate of ``cac certify`` in the run's learned metric, at the
run's λ, on 1 024 states the policy visited on the test bank, under the learned and the true
model (cached under ``OUT/certificates/`` with a fingerprint of the run's files, and certified
again when they changed); CMG steps and wall time. Per (system, method): the mean test MAUC
with its 95% CI over seeds, the interquartile mean, the median over seeds of the fraction of
visited states where C_M ≺ 0 and where the closed loop contracts at rate λ. Writes
``benchmarks/results/contraction.{md,json}``;
``cac report benchmarks/runs/contraction --out benchmarks/results/report --force`` writes Table 1
from the same runs (``--force``: it replaces the report there).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from cac.algos.methods import method_parts
from cac.algos.presets import check_read, parse_overrides
from cac.eval.metrics import mean_ci95
from cac.experiments.report import interquartile_mean
from cac.experiments.sweep import Job, check_existing, finished_record, plan, run_sweep
from cac.io import write_json
from cac.rundir import RunPaths
from cac.runtime import SYSTEMS, machine_info, write_report
from cac.systems import make_system

METHODS = ("cac", "ppo", "cac-fixed-metric", "cac-no-entropy", "cac-identity-penalty")
STATES = 1024


def applies(system: str, method: str, overrides: dict[str, Any]) -> bool:
    """Whether ``method`` is a distinct method on ``system`` in ``quick`` with ``overrides``:
    the identity-penalty ablation needs a certificate penalty (the others always apply)."""
    if method != "cac-identity-penalty":
        return True
    from cac.algos.presets import preset_config

    return preset_config("cac", system, "quick", 0, **overrides).cac.actor_certificate > 0


def jobs_of(
    systems: list[str],
    methods: list[str],
    seeds: int,
    root: Path,
    overrides: dict[str, Any] | None = None,
) -> list[Job]:
    """Every job of the table: each system with the methods that apply to it."""
    return [
        job
        for system in systems
        for method in methods
        if applies(system, method, overrides or {})
        for job in plan([system], [method], range(seeds), "quick", root, overrides)
    ]


def certificate(job: Job, root: Path) -> dict[str, Any] | None:
    """The test-bank certificate of a finished run with a metric (cached), else None."""
    run = RunPaths.of(job.out)
    if not (run.metric.is_file() and run.policy.is_file() and run.dynamics.is_dir()):
        return None
    config = job.config()
    fingerprint = {
        "lam": config.cac.ccm.lam,
        "states": STATES,
        **{
            name: hashlib.sha256(path.read_bytes()).hexdigest()
            for name, path in (
                ("policy", run.policy),
                ("metric", run.metric),
                ("dynamics", run.dynamics / "model.pt"),
            )
        },
    }
    # Laid out as the sweep's run directories (a module:Class under its registry name).
    cache = (root / "certificates" / Path(job.out).relative_to(root / "runs")).with_suffix(".json")
    if cache.is_file():
        cached = json.loads(cache.read_text())
        if cached.get("run_fingerprint") == fingerprint:
            return cached  # else of another run (retrained, moved in) or an older format
    from cac.algos.fit_dynamics import load_dynamics
    from cac.certificates.metric import load_metric
    from cac.experiments.certify import certify
    from cac.models.policy import load_policy

    learned = load_dynamics(run.dynamics)
    report = certify(
        learned,
        make_system(job.system),
        load_metric(run.metric),
        load_policy(run.policy),
        config.cac.ccm.lam,
        STATES,
        seed=job.seed,
    )
    report["run_fingerprint"] = fingerprint
    write_json(cache, report)
    return report


def summarise(results: list[dict[str, Any]], root: Path) -> list[dict[str, Any]]:
    cells: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in results:
        if r["status"] != "failed":
            cells.setdefault((r["system"], r["method"]), []).append(r)
    rows = []
    for (system, method), done in sorted(cells.items()):
        mauc = np.array([r["summary"]["mauc_mean"] for r in done])
        mean, half = mean_ci95(mauc.tolist())
        found = [
            certificate(Job(**{k: r[k] for k in Job.__dataclass_fields__}), root) for r in done
        ]
        certs = [c for c in found if c is not None]

        def median(model: str, key: str, certs: list[dict[str, Any]] = certs) -> float | None:
            values = [c["trajectory"][model][key] for c in certs]
            return float(np.median(values)) if values else None

        rows.append(
            {
                "system": system,
                "method": method,
                "seeds": int(mauc.size),
                "test_mauc": float(mean),
                "ci95": None if half is None else float(half),
                "iqm": interquartile_mean(mauc),
                "C_M_fraction_learned": median("learned", "C_M_negative_fraction"),
                "C_M_fraction_true": median("true", "C_M_negative_fraction"),
                "C_M_attainable_true": median("true", "C_M_attainable_fraction"),
                "closed_loop_fraction_true": median("true", "closed_loop_contracting_fraction"),
                "cmg_steps": float(np.mean([r["summary"].get("cmg_steps", 0) for r in done])),
                "wall_seconds": float(np.mean([r["summary"]["wall_seconds"] for r in done])),
            }
        )
    return rows


def table(rows: list[dict[str, Any]]) -> list[str]:
    def pct(value: float | None) -> str:
        return "–" if value is None else f"{value:.0%}"

    lines = [
        "Test-bank MAUC (100 references × 10 initial errors; mean ± 1.96·s/√n over the n "
        "seeds, the project's 95% CI, which with 3 seeds covers about 81% (the t interval is "
        "2.2× wider); interquartile mean), `quick` preset. C_M ≺ 0 and closed-loop contraction, "
        "in the run's learned metric at its λ (the identity-penalty ablation's too: M = I is "
        f"only in its actor's penalty): median over seeds of the fraction of {STATES} visited "
        "test-bank states. Some K gives C_M ≺ 0: the "
        "states where a gain exists that would certify with the run's metric and control "
        "(Finsler's lemma; `cac certify`'s `C_M_attainable_fraction`).",
        "",
        "| system | method | seeds | test MAUC | IQM | C_M ≺ 0 (learned) | C_M ≺ 0 (true) "
        "| some K gives C_M ≺ 0 (true) | closed loop contracts (true) | CMG steps | wall (s) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        ci = "" if r["ci95"] is None else f" ± {r['ci95']:.3f}"
        lines.append(
            f"| {r['system']} | {r['method']} | {r['seeds']} | {r['test_mauc']:.3f}{ci} | "
            f"{r['iqm']:.3f} | {pct(r['C_M_fraction_learned'])} | {pct(r['C_M_fraction_true'])} "
            f"| {pct(r['C_M_attainable_true'])} | {pct(r['closed_loop_fraction_true'])} "
            f"| {r['cmg_steps']:.0f} | "
            f"{r['wall_seconds']:.0f} |"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--systems", default=SYSTEMS)
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--together",
        type=int,
        default=None,
        help="seeds trained in one process (default: as `cac sweep` chooses); fewer finish "
        "sooner, so less is lost when a session ends",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a dotted override of every job's quick preset, as `cac sweep --set` takes",
    )
    parser.add_argument("--out", default="benchmarks/runs/contraction")
    parser.add_argument("--results", default="benchmarks/results")
    parser.add_argument("--report-only", action="store_true", help="tabulate finished runs only")
    args = parser.parse_args(argv)
    root = Path(args.out)
    overrides = parse_overrides(args.set)
    methods = args.methods.split(",")
    check_read([method_parts(m)[0] for m in methods], args.systems.split(","), "quick", overrides)
    jobs = jobs_of(args.systems.split(","), methods, args.seeds, root, overrides)
    if args.report_only:
        check_existing(jobs)  # never tabulate a run of another config than the one asked for
        results = [finished_record(j) for j in jobs]
    else:
        results = run_sweep(jobs, root, workers=args.workers, together=args.together)
    rows = summarise(results, root)
    lines = table(rows)
    given = sys.argv[1:] if argv is None else argv
    command = " ".join(["python benchmarks/contraction.py", *given])
    write_report(
        Path(args.results),
        "contraction",
        "Issue 12: CAC, PPO, fixed metric and the ablations over 10 seeds",
        lines,
        machine_info(command),
        rows,
    )
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
