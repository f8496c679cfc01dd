"""MAUC against the level of one perturbation, for several runs side by side.

As in the report, a row (and a curve) pools the runs of one (system, method, preset, budget)
over seeds, and two runs of one (system, method, seed, preset, budget) are refused.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pandas as pd

from cac.eval.metrics import mean_ci95
from cac.eval.perturb import parse_perturbation
from cac.io import atomic_write, write_text
from cac.runs import evaluate_run, load_run_config, refuse_duplicates, run_label

ROW = ["system", "method", "preset", "total_steps"]
"""What one row of the table holds fixed; it pools the seeds of its runs and nothing else."""


def _spec(vary: str, level: float, base: str) -> str:
    if not math.isfinite(level):
        raise ValueError(f"--levels must be finite, got {level}")
    if vary in ("disturbance", "noise"):
        entry = f"{vary}={level}"
    elif vary in ("delay", "command_delay"):
        if level != int(level) or level < 0:
            raise ValueError(f"{vary} levels are whole steps, got {level}")
        entry = f"{vary}={int(level)}"
    elif vary.startswith("param:") and vary[6:]:
        entry = f"{vary[6:]}={level}"
    else:
        raise ValueError(
            f"--vary takes disturbance, noise, delay, command_delay or param:NAME, got {vary!r}"
        )
    return f"{base},{entry}" if base else entry


def robustness_sweep(
    runs: list[str], vary: str, levels: list[float], out: str | Path, base: str = ""
) -> dict[str, Any]:
    """Evaluate every run at every level; write robustness.{csv,md,png} to ``out``.

    Raises ``ValueError`` before evaluating anything when two of ``runs`` are one run, when a
    level repeats (its runs would be counted twice in a row's CI) or when one is not valid.
    """
    configs = [load_run_config(run) for run in runs]
    refuse_duplicates(zip(runs, configs, strict=True))
    repeated = sorted({lv for lv in levels if levels.count(lv) > 1})
    if repeated:
        raise ValueError(f"--levels repeats {', '.join(f'{lv:g}' for lv in repeated)}")
    specs = [_spec(vary, level, base) for level in levels]
    perturbations = [parse_perturbation(spec) for spec in specs]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for run, config in zip(runs, configs, strict=True):
        method = run_label(config)
        for level, spec, perturbation in zip(levels, specs, perturbations, strict=True):
            summary = evaluate_run(run, "test", perturbation=perturbation)
            rows.append(
                {
                    "run": str(run),
                    "method": method,
                    "system": config.system,
                    "seed": config.seed,
                    "preset": config.preset,
                    "total_steps": config.total_steps,
                    "vary": vary,
                    "level": level,
                    "perturbation": spec,
                    "mauc": summary["mauc_mean"],
                    "mauc_ci95": summary["mauc_ci95"],
                    "terminated_fraction": summary["terminated_fraction"],
                }
            )
    frame = pd.DataFrame(rows)
    atomic_write(out / "robustness.csv", lambda p: frame.to_csv(p, index=False))
    lines = [f"MAUC on the test bank against {vary} (mean ± 95% CI over the runs of each row)", ""]
    header = "| system | method | preset | budget | runs | "
    lines += [header + " | ".join(f"{lv:g}" for lv in levels) + " |"]
    lines += ["|---|---|---|---:|---:|" + "---:|" * len(levels)]
    for (system, method, preset, budget), group in frame.groupby(ROW, sort=False):
        cells = []
        for level in levels:
            mean, half = mean_ci95(group[group["level"] == level]["mauc"].to_numpy())
            cells.append(f"{mean:.2f}" + (f" ± {half:.2f}" if half is not None else ""))
        runs_n = group["run"].nunique()
        row = f"| {system} | {method} | {preset} | {budget:,} | {runs_n} | "
        lines.append(row + " | ".join(cells) + " |")
    table = "\n".join(lines)
    write_text(out / "robustness.md", table + "\n")
    _plot(frame, vary, out / "robustness.png")
    files = [str(out / n) for n in ("robustness.csv", "robustness.md", "robustness.png")]
    return {"table": table, "files": files, "rows": rows}


def _plot(frame: pd.DataFrame, vary: str, path: Path) -> None:
    from cac.eval.plots import plt, save_figure

    systems = list(dict.fromkeys(frame["system"]))
    fig, axes = plt.subplots(1, len(systems), figsize=(4.5 * len(systems), 3.5), squeeze=False)
    for ax, system in zip(axes[0], systems, strict=True):
        sub = frame[frame["system"] == system]
        rows = sub.groupby(ROW[1:], sort=False)
        # A method's name alone labels its curve unless it has runs of several presets/budgets.
        several = sub[ROW[1:]].drop_duplicates()["method"].value_counts() > 1
        for (method, preset, budget), group in rows:
            stats = group.groupby("level")["mauc"].mean()
            label = f"{method} ({preset}, {budget:,} steps)" if several[method] else method
            ax.plot(stats.index, stats.to_numpy(), "o-", label=label)
        ax.set_title(system)
        ax.set_xlabel(vary)
        ax.set_ylabel("MAUC (test bank)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
