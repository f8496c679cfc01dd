"""Table 1 and Figures 2 and 6 of the paper from run directories, and nothing else.

The report reads only each run's ``config.json``, ``summary.json`` and ``test/`` tables, so it
can be rebuilt at any time and from runs made on other machines.
"""

from __future__ import annotations

import platform
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from cac.eval.metrics import mean_ci95
from cac.io import atomic_write, write_text
from cac.runs import RunRecord, find_runs

METHOD_ORDER = ("cac", "cac-no-entropy", "c3m", "ppo", "sd-lqr", "lqr")
SYSTEM_ORDER = ("car", "pvtol", "neurallander", "quadrotor", "turtlebot")
COLOURS = dict(zip(METHOD_ORDER, ("C0", "C0", "C2", "C3", "C4", "C5"), strict=True))
"""One colour per method in every panel (the ablation shares CAC's, dashed)."""


def interquartile_mean(values: np.ndarray) -> float:
    """Mean of the values between the 25th and 75th percentiles (trimmed mean, 25% each side)."""
    v = np.sort(np.asarray(values, dtype=float))
    cut = int(np.floor(0.25 * v.size))
    kept = v[cut : v.size - cut] if v.size - 2 * cut > 0 else v
    return float(kept.mean())


def bootstrap_ci(
    values: np.ndarray, statistic=interquartile_mean, resamples: int = 2000, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap 95% interval of ``statistic`` over resampled seeds."""
    v = np.asarray(values, dtype=float)
    rng = np.random.default_rng(seed)
    stats = [statistic(rng.choice(v, v.size, replace=True)) for _ in range(resamples)]
    low, high = np.percentile(stats, [2.5, 97.5])
    return float(low), float(high)


def _ordered(values, order) -> list[str]:
    known = [v for v in order if v in values]
    return known + sorted(set(values) - set(known))


def table1(runs: list[RunRecord]) -> pd.DataFrame:
    """One row per (method, system): MAUC over seeds (mean, 95% CI, IQM, bootstrap CI), ms."""
    rows = []
    frame = pd.DataFrame(
        [
            {
                "method": r.method,
                "system": r.system,
                "seed": r.seed,
                "mauc": r.summary["mauc_mean"],
                "ms": r.summary["inference_ms"],
                "steps": r.summary.get("env_steps"),
                "preset": r.preset,
            }
            for r in runs
        ]
    )
    if frame.empty:
        return pd.DataFrame()
    for method in _ordered(frame["method"].unique(), METHOD_ORDER):
        for system in _ordered(frame["system"].unique(), SYSTEM_ORDER):
            group = frame[(frame["method"] == method) & (frame["system"] == system)]
            if group.empty:
                continue
            values = group["mauc"].to_numpy()
            mean, half = mean_ci95(values)
            low, high = bootstrap_ci(values)
            rows.append(
                {
                    "method": method,
                    "system": system,
                    "seeds": len(group),
                    "mauc_mean": mean,
                    "mauc_ci95": half,
                    "mauc_iqm": interquartile_mean(values),
                    "mauc_iqm_low": low,
                    "mauc_iqm_high": high,
                    "inference_ms": float(group["ms"].median()),
                    "env_steps": int(group["steps"].max())
                    if group["steps"].notna().any()
                    else None,
                    "preset": ",".join(sorted(group["preset"].unique())),
                }
            )
    return pd.DataFrame(rows)


def _cell(row: pd.Series, latex: bool = False) -> str:
    pm = r" $\pm$ " if latex else " ± "
    ci = "" if pd.isna(row["mauc_ci95"]) else f"{pm}{row['mauc_ci95']:.2g}"
    return f"{row['mauc_mean']:.2f}{ci}"


def table_markdown(table: pd.DataFrame) -> str:
    systems = _ordered(table["system"].unique(), SYSTEM_ORDER)
    head = "| method | " + " | ".join(systems) + " | " + " | ".join(f"ms: {s}" for s in systems)
    lines = [head + " |", "|---|" + "---:|" * (2 * len(systems))]
    for method in _ordered(table["method"].unique(), METHOD_ORDER):
        sub = table[table["method"] == method].set_index("system")
        cells = [_cell(sub.loc[s]) if s in sub.index else "–" for s in systems]
        ms = [f"{sub.loc[s, 'inference_ms']:.3g}" if s in sub.index else "–" for s in systems]
        lines.append(f"| {method} | " + " | ".join(cells + ms) + " |")
    lines += ["", "Interquartile mean over seeds [bootstrap 95% CI]:", ""]
    lines += ["| method | " + " | ".join(systems) + " |", "|---|" + "---:|" * len(systems)]
    for method in _ordered(table["method"].unique(), METHOD_ORDER):
        sub = table[table["method"] == method].set_index("system")
        cells = [
            f"{sub.loc[s, 'mauc_iqm']:.2f} [{sub.loc[s, 'mauc_iqm_low']:.2f}, "
            f"{sub.loc[s, 'mauc_iqm_high']:.2f}]"
            if s in sub.index
            else "–"
            for s in systems
        ]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table_latex(table: pd.DataFrame) -> str:
    systems = _ordered(table["system"].unique(), SYSTEM_ORDER)
    lines = [
        r"\begin{tabular}{l" + "r" * (2 * len(systems)) + "}",
        r"\toprule",
        "method & "
        + " & ".join(systems)
        + " & "
        + " & ".join(f"ms: {s}" for s in systems)
        + r" \\",
        r"\midrule",
    ]
    for method in _ordered(table["method"].unique(), METHOD_ORDER):
        sub = table[table["method"] == method].set_index("system")
        cells = [_cell(sub.loc[s], latex=True) if s in sub.index else "--" for s in systems]
        ms = [f"{sub.loc[s, 'inference_ms']:.3g}" if s in sub.index else "--" for s in systems]
        lines.append(method.replace("-", "{-}") + " & " + " & ".join(cells + ms) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def error_curves(runs: list[RunRecord]) -> pd.DataFrame:
    """Mean normalised error over the episodes alive at each time, per run: tidy table."""
    rows = []
    for r in runs:
        steps = pd.read_csv(
            r.paths.evaluation("test") / "steps.csv", usecols=["step", "time", "norm_error"]
        )
        curve = steps.groupby("step", as_index=False).agg(
            time=("time", "first"), norm_error=("norm_error", "mean")
        )
        curve["method"], curve["system"], curve["seed"] = r.method, r.system, r.seed
        rows.append(curve)
    return pd.concat(rows, ignore_index=True) if rows else pd.DataFrame()


def figure2(curves: pd.DataFrame, out: Path) -> list[Path]:
    """Normalised tracking error over time: mean and 95% band over seeds, a panel per system."""
    from cac.eval.plots import plt, save_figure

    systems = _ordered(curves["system"].unique(), SYSTEM_ORDER)
    fig, axes = plt.subplots(1, len(systems), figsize=(4 * len(systems), 3.2), squeeze=False)
    for ax, system in zip(axes[0], systems, strict=True):
        sub = curves[curves["system"] == system]
        for method in _ordered(sub["method"].unique(), METHOD_ORDER):
            m = sub[sub["method"] == method]
            stats = m.groupby("time")["norm_error"].agg(["mean", "std", "count"]).reset_index()
            half = 1.96 * stats["std"].fillna(0) / np.sqrt(stats["count"])
            style = "--" if method == "cac-no-entropy" else "-"
            colour = COLOURS.get(method, "C7")
            ax.plot(stats["time"], stats["mean"], style, color=colour, label=method)
            ax.fill_between(
                stats["time"], stats["mean"] - half, stats["mean"] + half, alpha=0.2, color=colour
            )
        ax.set_title(system)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("normalised tracking error")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, out / "figure2_tracking_error", ("png", "pdf"))


def figure6(runs: list[RunRecord], out: Path) -> list[Path]:
    """Trajectories of every method on one shared test reference (reference 0, error 0)."""
    from cac.eval.plots import plt, save_figure
    from cac.systems import make_system

    systems = _ordered({r.system for r in runs}, SYSTEM_ORDER)
    fig, axes = plt.subplots(1, len(systems), figsize=(4 * len(systems), 3.8), squeeze=False)
    for ax, system in zip(axes[0], systems, strict=True):
        spec = make_system(system).spec
        a, b = (spec.state_names[i] for i in spec.position_idx[:2])
        drawn_reference = False
        chosen: dict[str, RunRecord] = {}
        for r in sorted((r for r in runs if r.system == system), key=lambda r: r.seed):
            chosen.setdefault(r.method, r)
        for method in _ordered(chosen, METHOD_ORDER):
            r = chosen[method]
            episodes = pd.read_csv(r.paths.evaluation("test") / "episodes.csv")
            pick = episodes[(episodes["reference"] == 0) & (episodes["initial_error"] == 0)]
            episode = int(pick["episode"].iloc[0])
            steps = pd.read_csv(r.paths.evaluation("test") / "steps.csv")
            steps = steps[steps["episode"] == episode]
            if not drawn_reference:
                ax.plot(steps[f"xref_{a}"], steps[f"xref_{b}"], "k--", lw=2, label="reference")
                drawn_reference = True
            style = "--" if method == "cac-no-entropy" else "-"
            colour = COLOURS.get(method, "C7")
            ax.plot(
                steps[f"x_{a}"],
                steps[f"x_{b}"],
                style,
                color=colour,
                label=f"{method} (seed {r.seed})",
            )
        ax.set_title(system)
        ax.set_xlabel(a)
        ax.set_ylabel(b)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, out / "figure6_trajectories", ("png", "pdf"))


def build_report(root: str | Path, out: str | Path) -> dict[str, Any]:
    """Write Table 1 (md, csv, tex), Figures 2 and 6 (png, pdf) and a README of the setup."""
    import torch

    import cac
    from cac.eval.banks import bank_seed

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs, unfinished = find_runs(root)
    if not runs:
        raise ValueError(f"no finished runs (summary.json) under {root}")
    table = table1(runs)
    atomic_write(out / "table1.csv", lambda p: table.to_csv(p, index=False))
    markdown = table_markdown(table)
    write_text(out / "table1.md", markdown)
    write_text(out / "table1.tex", table_latex(table))
    curves = error_curves(runs)
    atomic_write(out / "figure2_curves.csv", lambda p: curves.to_csv(p, index=False))
    figures = [*figure2(curves, out), *figure6(runs, out)]
    systems = _ordered({r.system for r in runs}, SYSTEM_ORDER)
    budgets = table.pivot_table(index="method", columns="system", values="env_steps", aggfunc="max")
    seeds = sorted({r.seed for r in runs})
    lines = [
        "# Table 1 and Figures 2 and 6",
        "",
        f"Built from {len(runs)} finished runs under `{root}`"
        + (f" ({len(unfinished)} unfinished, left out)" if unfinished else "")
        + ".",
        "",
        "MAUC on each system's fixed test bank (10 references × 10 initial errors, bank seeds "
        + ", ".join(f"{s}: {bank_seed(s, 'test')}" for s in systems)
        + "), deterministic actions; the policy of each run chosen on its validation bank. "
        "Mean ± 1.96·s/√n over seeds (n = seeds), then the interquartile mean with a "
        "percentile-bootstrap 95% interval. ms: median single-state inference time, one thread.",
        "",
        markdown,
        f"Seeds: {seeds}. Presets: {', '.join(sorted({r.preset for r in runs}))}.",
        "",
        "Simulated env-steps per run (every step counted, model data included):",
        "",
        _frame_markdown(budgets),
        "",
        f"Versions: cac {cac.__version__}, torch {torch.__version__}, "
        f"python {platform.python_version()}, {platform.platform()}.",
        "",
        "![Figure 2](figure2_tracking_error.png)",
        "",
        "![Figure 6](figure6_trajectories.png)",
        "",
    ]
    write_text(out / "README.md", "\n".join(lines))
    return {
        "runs": len(runs),
        "unfinished": [str(u) for u in unfinished],
        "files": sorted(
            str(p)
            for p in [
                *figures,
                *(out / n for n in ("table1.md", "table1.csv", "table1.tex", "README.md")),
            ]
        ),
    }


def _frame_markdown(frame: pd.DataFrame) -> str:
    """A small pivot table as Markdown (pandas' own needs the optional tabulate)."""
    columns = [str(c) for c in frame.columns]
    lines = ["| | " + " | ".join(columns) + " |", "|---|" + "---:|" * len(columns)]
    for index, row in frame.iterrows():
        cells = ["–" if pd.isna(v) else f"{int(v):,}" for v in row]
        lines.append(f"| {index} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
