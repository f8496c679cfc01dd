"""What the learned metric weighs, and where each method's tracking error lies.

    python benchmarks/metric_shape.py --system turtlebot \\
        --runs table=benchmarks/runs/contraction \\
        --runs wub1=benchmarks/runs/tuning-condition/cac-wub1 --out benchmarks/results

For every finished run of the system under each named directory: the mean |δx| per state
coordinate (angles wrapped) over 2 048 states its policy visited on the **validation** bank, and,
for a run with a CMG, the metric of its reward, M̄ = M·n·s / tr M (trace-normalised, as
``cac.reward_metric = "normalised"`` has it), at those states: its mean diagonal and its median
condition number λ_max / λ_min. Per (label, method): the mean over seeds. The MAUC weighs every
coordinate of δx alike (Euclidean norm), so a metric that weighs one coordinate little lets the
policy leave its error there. Beside it, after the fact (nothing is chosen on it), the run's test
MAUC, and on the episodes of the test bank's first 10 references (the run's ``test/steps.csv``,
where it was kept) the MAUC and the same MAUC of the position coordinates alone (‖δp‖
normalised by its initial value). Writes ``OUT/metric_shape_SYSTEM.{md,json}``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cac.eval.metrics import mean_ci95
from cac.runs import RunRecord, find_runs
from cac.runtime import labelled_path, machine_info, write_report

STATES = 2048


def position_mauc(record: RunRecord) -> tuple[float, float] | None:
    """On the episodes ``test/steps.csv`` holds (the test bank's first 10 references): the mean
    MAUC, and the mean MAUC of ‖δp‖ / ‖δp₀‖ (position coordinates only); None where the run
    kept no per-step table."""
    import pandas as pd

    from cac.eval.metrics import mauc
    from cac.systems import make_system

    steps_csv = Path(record.path) / "test" / "steps.csv"
    if not steps_csv.is_file():
        return None
    system = make_system(record.system)
    names = [system.spec.state_names[i] for i in system.spec.position_idx]
    steps = pd.read_csv(steps_csv)
    episodes = pd.read_csv(steps_csv.with_name("episodes.csv")).set_index("episode")
    held = np.sort(steps["episode"].unique())
    episodes = episodes.loc[held]
    row = np.searchsorted(held, steps["episode"].to_numpy())
    error = np.sqrt(sum((steps[f"x_{c}"] - steps[f"xref_{c}"]) ** 2 for c in names))
    grid = np.zeros((len(held), int(steps["step"].max()) + 1))
    grid[row, steps["step"].to_numpy()] = error.to_numpy()
    per_episode = mauc(
        torch.tensor(grid / grid[:, :1]),
        torch.tensor(episodes["steps"].to_numpy()),
        torch.tensor(episodes["length"].to_numpy()),
        system.spec.dt,
    )
    return float(episodes["mauc"].mean()), float(per_episode.mean())


def shape_of(record: RunRecord) -> dict[str, Any]:
    """Per-coordinate mean |δx| on visited validation states, and the reward metric's shape."""
    from cac.certificates.metric import load_metric
    from cac.experiments.certify import trajectory_states
    from cac.models.policy import load_policy
    from cac.rundir import RunPaths
    from cac.systems import make_system

    run = RunPaths.of(record.path)
    system = make_system(record.system)
    states = trajectory_states(system, load_policy(run.policy), STATES, record.seed, "validation")
    error = system.state_error(states.x, states.x_ref).abs().mean(0)
    out: dict[str, Any] = {
        "error": error.tolist(),
        "diagonal": None,
        "condition": None,
        "test_mauc": record.summary["mauc_mean"],
        "position_mauc": position_mauc(record),
    }
    if run.metric.is_file():
        with torch.no_grad():
            M = load_metric(run.metric).M(states.x)
        n = system.n
        M_bar = (
            M * (n * record.config.cac.metric_scale) / M.diagonal(0, -2, -1).sum(-1)[:, None, None]
        )
        eig = torch.linalg.eigvalsh(M_bar)
        out["diagonal"] = M_bar.diagonal(0, -2, -1).mean(0).tolist()
        out["condition"] = float((eig[:, -1] / eig[:, 0]).median())
    return out


def _with_ci(value: tuple[float, float | None]) -> str:
    mean, half = value
    return f"{mean:.3f}" if half is None else f"{mean:.3f} ± {half:.3f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--system", required=True)
    parser.add_argument(
        "--runs",
        action="append",
        required=True,
        type=labelled_path,
        metavar="LABEL=DIR",
        help="a sweep or study directory",
    )
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args(argv)
    from cac.systems import make_system

    names = make_system(args.system).spec.state_names
    rows = []
    for label, root in args.runs:
        records, _ = find_runs(root)
        cells: dict[str, list[dict[str, Any]]] = {}
        for record in records:
            if record.system == args.system and (Path(record.path) / "policy.pt").is_file():
                cells.setdefault(record.method, []).append(shape_of(record))
        for method, shapes in sorted(cells.items()):
            with_metric = [s for s in shapes if s["diagonal"] is not None]
            rows.append(
                {
                    "label": label,
                    "method": method,
                    "seeds": len(shapes),
                    "error": np.mean([s["error"] for s in shapes], 0).tolist(),
                    "diagonal": np.mean([s["diagonal"] for s in with_metric], 0).tolist()
                    if with_metric
                    else None,
                    "condition": float(np.mean([s["condition"] for s in with_metric]))
                    if with_metric
                    else None,
                    "test_mauc": float(np.mean([s["test_mauc"] for s in shapes])),
                    "first10_mauc": float(np.mean([k[0] for k in kept]))
                    if (kept := [s["position_mauc"] for s in shapes if s["position_mauc"]])
                    else None,
                    "first10_position_mauc": mean_ci95([k[1] for k in kept]) if kept else None,
                    "position_seeds": len(kept),
                }
            )
    coords = " | ".join(f"\\|δ{c}\\|" for c in names)
    table = [
        f"{args.system}: mean |δx| per coordinate on {STATES} visited validation states, and the "
        "reward metric M̄'s mean diagonal and median condition number (means over seeds).",
        "",
        f"| runs | method | seeds | {coords} | M̄ diagonal | cond M̄ | test MAUC "
        "| first 10 references: MAUC, MAUC of ‖δp‖ ± 95% CI over seeds (seeds) |",
        "|---|---|---:|" + "---:|" * len(names) + "---|---:|---:|---:|",
    ]
    for r in rows:
        err = " | ".join(f"{e:.4f}" for e in r["error"])
        diag = "–" if r["diagonal"] is None else ", ".join(f"{d:.2f}" for d in r["diagonal"])
        cond = "–" if r["condition"] is None else f"{r['condition']:.1f}"
        position = (
            "–"
            if r["first10_mauc"] is None
            else f"{r['first10_mauc']:.3f}, {_with_ci(r['first10_position_mauc'])} "
            f"({r['position_seeds']})"
        )
        table.append(
            f"| {r['label']} | {r['method']} | {r['seeds']} | {err} | {diag} | {cond} "
            f"| {r['test_mauc']:.3f} | {position} |"
        )
    given = sys.argv[1:] if argv is None else argv
    write_report(
        Path(args.out),
        f"metric_shape_{args.system}",
        f"What the learned metric weighs: {args.system}",
        table,
        machine_info(" ".join(["python benchmarks/metric_shape.py", *given])),
        rows,
    )
    print("\n".join(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
