"""Test-bank MAUC and training speed per algorithm, ``quick`` preset, several seeds.

    python benchmarks/train_quick.py [--systems car,pvtol,...] [--algos cac,ppo] [--seeds 3]
        [--workers 2] [--runs benchmarks/runs] [--out benchmarks/results] [--name train_quick]

Any of the algorithms cac, ppo, c3m, lqr, sd-lqr can be listed.
Each job is ``cac train --preset quick`` in its own process with one torch thread; finished
runs (summary.json present) are skipped, interrupted ones resumed. Writes ``train_quick.md``
and ``train_quick.json``: MAUC mean ± 95% CI over seeds per (system, algo) next to the paper's
figure, end-to-end env-steps/s, and for CAC on the Car the wall-clock until the validation
MAUC first reached the paper's 1.7.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd

from cac.eval.metrics import mean_ci95
from cac.experiments.published import TABLE1
from cac.runtime import SYSTEMS, machine_info, write_report


def run_job(system: str, algo: str, seed: int, runs: Path) -> dict[str, object]:
    out = runs / f"{system}-{algo}-{seed}"
    summary = out / "summary.json"
    if summary.is_file():
        return json.loads(summary.read_text())
    command = ["cac", "train", "--system", system, "--algo", algo, "--preset", "quick"]
    command += ["--seed", str(seed), "--out", str(out), "--json"]
    if (out / "config.json").is_file():
        command.append("--resume")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    done = subprocess.run(command, capture_output=True, text=True, env=env)
    if done.returncode != 0:
        return {"system": system, "algo": algo, "seed": seed, "error": done.stderr[-2000:]}
    print(f"done {out}", flush=True)
    return json.loads(done.stdout)


def _finite(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def _num(value: float | None) -> str:
    return "–" if value is None else f"{value:.3g}"


def time_to(run_dir: Path, target: float) -> float | None:
    metrics = pd.read_csv(run_dir / "metrics.csv")
    reached = metrics[metrics["validation_mauc"] <= target]
    return None if reached.empty else float(reached["wall_seconds"].iloc[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", default=SYSTEMS)
    parser.add_argument("--algos", default="cac,ppo")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--runs", type=Path, default=Path(__file__).parent / "runs")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument(
        "--report-only", action="store_true", help="tabulate finished runs, start none"
    )
    parser.add_argument("--name", default="train_quick", help="stem of the result files")
    args = parser.parse_args()
    systems, algos = args.systems.split(","), args.algos.split(",")
    jobs = [(s, a, seed) for s in systems for seed in range(args.seeds) for a in algos]
    if args.report_only:
        done = [args.runs / f"{s}-{a}-{seed}" / "summary.json" for s, a, seed in jobs]
        results = [json.loads(p.read_text()) for p in done if p.is_file()]
    else:
        with ThreadPoolExecutor(args.workers) as pool:
            results = list(pool.map(lambda job: run_job(*job, args.runs), jobs))
    failed = [r for r in results if "error" in r]
    for r in failed:
        print(f"FAILED {r['system']} {r['algo']} seed {r['seed']}:\n{r['error']}", file=sys.stderr)
    frame = pd.DataFrame([r for r in results if "error" not in r])
    lines = [
        "| system | algo | seeds | test MAUC (mean ± 95% CI over seeds) | paper | "
        "env-steps/s | wall per run (s) | ms per step |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    rows = []
    for (system, algo), group in frame.groupby(["system", "algo"], sort=False):
        mean, half = mean_ci95(group["mauc_mean"].to_numpy())
        paper = TABLE1.get((algo, system), (None,))[0]
        row = {
            "system": system,
            "algo": algo,
            "seeds": len(group),
            "mauc_per_seed": group["mauc_mean"].round(4).tolist(),
            "mauc_mean": mean,
            "mauc_ci95": half,
            "paper": paper,
            "env_steps_per_s": _finite(group["env_steps_per_s"].astype(float).mean()),
            "wall_seconds": float(group["wall_seconds"].mean()),
            "inference_ms": float(group["inference_ms"].median()),
        }
        rows.append(row)
        ci = f" ± {half:.2f}" if half is not None else ""
        lines.append(
            f"| {system} | {algo} | {len(group)} | {mean:.2f}{ci} | "
            f"{paper if paper is not None else '–'} | {_num(row['env_steps_per_s'])} | "
            f"{row['wall_seconds']:.0f} | {row['inference_ms']:.3f} |"
        )
    if "car" in systems and "cac" in algos:
        car_runs = [args.runs / f"car-cac-{seed}" for seed in range(args.seeds)]
        target = TABLE1[("cac", "car")][0]
        times = [time_to(r, target) for r in car_runs if (r / "summary.json").is_file()]
        text = ", ".join("not reached" if t is None else f"{t:.0f} s" for t in times)
        reached = [t for t in times if t is not None]
        lines += ["", f"CAC on the Car, wall-clock to validation MAUC ≤ {target} per seed: {text}"]
        if reached:
            lines[-1] += f" (median {np.median(reached):.0f} s)"
        rows.append({"car_cac_seconds_to_1.7": times})
    for r in failed:
        lines.append(f"\nFAILED: {r['system']} {r['algo']} seed {r['seed']}")
    command = (
        f"python benchmarks/train_quick.py --systems {args.systems} --algos {args.algos} "
        f"--seeds {args.seeds} --workers {args.workers} --name {args.name}"
    )
    title = f"{', '.join(algos)}, quick preset: test-bank MAUC over seeds"
    print(write_report(args.out, args.name, title, lines, machine_info(command), rows))


if __name__ == "__main__":
    main()
