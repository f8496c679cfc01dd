"""Does robustness go with contraction? The contraction each loop keeps on a mismatched plant.

    python benchmarks/contraction_under_mismatch.py --studies pvtol-mass,turtlebot-c1
        [--root benchmarks/results/robustness-v3] [--report-only]

The paper's claim is that a contracting closed loop is robust. For each model-mismatch study of
``cac robustness`` (``ROOT/STUDY/robustness.csv``, ``--vary param:NAME``: the plant's constant
NAME scaled by each level), every run's policy is rolled out on 100 test-bank references (the
first initial error of each; the references are the nominal system's, as ``cac robustness``
scores it) tracked by the *perturbed* plant, and the simulator's step is linearised
along the episodes as ``cac certify`` does (:func:`cac.certificates.statistics.
realised_contraction`: Euler, K zero where the control saturates, rows zero where the clip to X
holds a coordinate): the realised Euclidean rate −ln σ_max(Φ_T) / (T·dt), median over episodes.
No metric is needed, so every method is measured alike.

For each level: Spearman's ρ over the study's runs (all methods pooled) between the test MAUC
the study measured there and (a) the rate at the nominal plant, (b) the rate at that level's
plant; and, for a method with at least 5 runs there, the same ρ over its runs alone, whose
rates differ by seed only. ``A+B`` pools studies A and B of the same constant (other runs).
ρ < 0 says the faster a loop contracts, the lower (better) its MAUC. Cells (run, level) are
cached in the JSON (an interrupted run resumes); writes
``benchmarks/results/contraction_under_mismatch.{md,json}``.
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cac.runtime import cached_cells, publish

EPISODES = 100
WITHIN_MIN = 5
"""Runs a method needs in a study for its own (within-method) ρ to be shown."""


def rate_cell(run: str, name: str, factor: float) -> dict[str, Any]:
    """The realised contraction of ``run``'s policy on its system, constant ``name`` × factor."""
    from cac.certificates.statistics import realised_contraction
    from cac.experiments.certify import episode_trajectories, load_feedback_policy
    from cac.rundir import RunPaths
    from cac.systems import make_system

    paths = RunPaths.of(Path(run))
    policy = load_feedback_policy(paths.policy)
    system = make_system(Path(run).parts[-3])
    plant = system.with_params(**{name: getattr(system.params, name) * factor})
    # The references are the nominal system's, as ``cac robustness`` scores the perturbed plant.
    trajectory, steps = episode_trajectories(system, policy, EPISODES, plant=plant)
    report = realised_contraction(plant, None, trajectory, steps, policy.mean, plant.spec.dt, 0.5)
    return {"rate_median": report["euclidean"]["rate_median"]}


def spearman(a: list[float], b: list[float]) -> float:
    """Spearman's rank correlation (no ties expected among continuous figures)."""
    ra, rb = (np.argsort(np.argsort(v)).astype(float) for v in (a, b))
    return float(np.corrcoef(ra, rb)[0, 1])


def study_rows(paths: list[Path]) -> tuple[str, dict[str, dict[float, float]], dict[str, str]]:
    """The varied constant, each run's MAUC per level, and each run's method (with the sweep
    root it comes from), from one or more studies of the same constant."""
    mauc: dict[str, dict[float, float]] = defaultdict(dict)
    method: dict[str, str] = {}
    names = set()
    for path in paths:
        with path.open() as handle:
            for row in csv.DictReader(handle):
                kind, _, name = row["vary"].partition(":")
                if kind != "param":
                    raise ValueError(f"{path}: not a model-mismatch study (vary = {row['vary']})")
                names.add(name)
                mauc[row["run"]][float(row["level"])] = float(row["mauc"])
                method[row["run"]] = f"{row['method']} ({Path(row['run']).parts[-5]})"
    if len(names) != 1:
        raise ValueError(f"{', '.join(map(str, paths))} vary {len(names)} constants, not one")
    return names.pop(), dict(mauc), method


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--studies",
        default="pvtol-mass+pvtol-mass-no-penalty,pvtol-mass-10-seeds+pvtol-mass-no-penalty-10-seeds,"
        "turtlebot-c1,quadrotor-gravity",
    )
    parser.add_argument("--root", default="benchmarks/results/robustness-v3")
    parser.add_argument("--out", default="benchmarks/results/contraction_under_mismatch")
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    studies = {
        study: study_rows([Path(args.root) / part / "robustness.csv" for part in study.split("+")])
        for study in args.studies.split(",")
    }
    keys = [
        f"{run}|{name}|{level}"
        for name, mauc, _ in studies.values()
        for run, levels in mauc.items()
        for level in levels
    ]

    def compute(key: str) -> dict[str, Any]:
        run, name, level = key.split("|")
        return rate_cell(run, name, float(level))

    out = Path(args.out)
    # The cells, and so the report, are the same with --report-only: name the computing command.
    command = " ".join(["python", *(a for a in sys.argv if a != "--report-only")])
    todo = [] if args.report_only else keys
    data = cached_cells(out.with_suffix(".json"), todo, compute, command)
    cells = data["cells"]
    lines = [
        "# Issue 12: does robustness go with contraction? The loops' contraction on a "
        "mismatched plant",
        "",
        f"Command: `{command}` (see the script's docstring for the protocol). Rate: the realised "
        "Euclidean contraction rate (1/s), median over 100 test-bank episodes of the plant at "
        "that level; MAUC: the study's test MAUC there. ρ: Spearman over the study's runs, "
        "methods pooled, of MAUC against the nominal plant's rate and against that level's rate "
        "(negative: faster contraction, lower error).",
    ]
    for study, (name, mauc, method) in studies.items():
        runs = sorted(mauc)
        levels = sorted({level for run in runs for level in mauc[run]})
        nominal = {run: cells[f"{run}|{name}|1.0"]["rate_median"] for run in runs}
        lines += [
            "",
            f"## {study} ({name} × level; {len(runs)} runs)",
            "",
            "| run | method | " + " | ".join(f"× {lv:g}: rate / MAUC" for lv in levels) + " |",
            "|---|---|" + "---:|" * len(levels),
        ]
        for run in runs:
            figures = [
                f"{cells[f'{run}|{name}|{lv}']['rate_median']:.3f} / {mauc[run][lv]:.2f}"
                for lv in levels
            ]
            lines.append(f"| `{run}` | {method[run]} | " + " | ".join(figures) + " |")
        rho_nominal, rho_level = [], []
        for lv in levels:
            score = [mauc[run][lv] for run in runs]
            rho_nominal.append(spearman([nominal[run] for run in runs], score))
            at_level = [cells[f"{run}|{name}|{lv}"]["rate_median"] for run in runs]
            rho_level.append(spearman(at_level, score))
        lines += [
            "| ρ(MAUC, nominal rate) | | " + " | ".join(f"{r:+.2f}" for r in rho_nominal) + " |",
            "| ρ(MAUC, rate at the level) | | " + " | ".join(f"{r:+.2f}" for r in rho_level) + " |",
        ]
        # Within one method the rates differ by seed only: no method-level confound.
        for group in sorted(set(method.values())):
            members = [run for run in runs if method[run] == group]
            if len(members) < WITHIN_MIN:
                continue
            within = [
                spearman(
                    [cells[f"{run}|{name}|{lv}"]["rate_median"] for run in members],
                    [mauc[run][lv] for run in members],
                )
                for lv in levels
            ]
            lines.append(
                f"| ρ within {group} ({len(members)} runs), rate at the level | | "
                + " | ".join(f"{r:+.2f}" for r in within)
                + " |"
            )
    publish(out.with_suffix(".md"), lines, data.get("machine", {}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
