"""Table 1 and Figures 2 and 6 of the paper from run directories, and nothing else.

The report reads only each run's ``config.json``, ``summary.json`` and ``test/`` tables, so it
can be rebuilt at any time and from runs made on other machines. The figures need two small
tables of ``test/`` that runs scored before them lack; ``complete`` writes them first from a
re-evaluation checked against the run's recorded episodes.

A row of the table pools the seeds of one (method, system, preset, budget) and nothing more:
runs of the same method and system with another preset, another ``total_steps`` or other
hyper-parameters (a variant, :func:`cac.runs.variant_of`: ``ppo [ppo.clip=0.1]``) are another
row, and Figures 2 and 6 draw one curve per row. Two runs of one (system, method, seed, preset,
budget) are refused rather than pooled, since the mean would count that seed twice; robustness
and sim-to-real refuse them through the same :func:`cac.runs.refuse_duplicates`.
"""

from __future__ import annotations

import platform
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from cac.algos.presets import PRESETS
from cac.eval.harness import CURVE_TABLE, TRAJECTORY_TABLE
from cac.eval.metrics import mean_ci95
from cac.experiments.published import TABLE1, published_cell
from cac.io import atomic_write, write_text
from cac.runs import (
    RunRecord,
    complete_figure_tables,
    find_runs,
    has_figure_tables,
    refuse_duplicates,
)

METHOD_ORDER = (
    "cac",
    "cac-no-entropy",
    "cac-identity-penalty",
    "cac-fixed-metric",
    "c3m",
    "ppo",
    "sd-lqr",
    "lqr",
)
SYSTEM_ORDER = ("car", "pvtol", "neurallander", "quadrotor", "turtlebot")
COLOURS = dict(zip(METHOD_ORDER, ("C0", "C0", "C6", "C1", "C2", "C3", "C4", "C5"), strict=True))
"""One colour per method in every panel (the no-entropy ablation shares CAC's, dashed)."""

ROW = ("method", "system", "preset", "total_steps")
"""What one table row holds fixed; it pools the seeds of its runs and nothing else."""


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


def _rank(value: str, order: tuple[str, ...]) -> tuple[int, str]:
    """Sort key: the known names in ``order``, then the others alphabetically."""
    return (order.index(value), "") if value in order else (len(order), value)


def _base(method: str) -> str:
    """The method of a row's label without its variant: ``ppo [ppo.clip=0.1]`` → ``ppo``."""
    return method.split(" [", 1)[0]


def _row_key(key: tuple[Any, ...]) -> tuple[Any, ...]:
    """Sort key of a (method, system, preset, total_steps) row: a variant after its method."""
    method, system, preset, steps = key
    return (
        _rank(_base(method), METHOD_ORDER),
        method,
        _rank(system, SYSTEM_ORDER),
        _rank(preset, PRESETS),
        steps,
    )


def _rows(frame: pd.DataFrame) -> list[tuple[tuple[Any, ...], pd.DataFrame]]:
    """The runs of ``frame`` grouped by :data:`ROW`, in method, system, preset, budget order."""
    groups = [(tuple(key), group) for key, group in frame.groupby(list(ROW), sort=False)]
    return sorted(groups, key=lambda g: _row_key(g[0]))


def _seed_list(seeds: Iterable[int]) -> str:
    return ", ".join(str(s) for s in sorted(seeds))


def table1(runs: list[RunRecord]) -> pd.DataFrame:
    """One row per (method, system, preset, budget): MAUC over seeds (mean, 95% CI, IQM,
    bootstrap CI), ms; duplicate runs are refused (:func:`refuse_duplicates`)."""
    refuse_duplicates((r.path, r.config) for r in runs)
    frame = pd.DataFrame(
        [
            {
                "method": r.method,
                "system": r.system,
                "preset": r.preset,
                "total_steps": r.total_steps,
                "seed": r.seed,
                "mauc": r.summary["mauc_mean"],
                "ms": r.summary["inference_ms"],
                "steps": r.summary.get("env_steps"),
            }
            for r in runs
        ]
    )
    if frame.empty:
        return pd.DataFrame()
    rows = []
    for (method, system, preset, budget), group in _rows(frame):
        values = group["mauc"].to_numpy()
        mean, half = mean_ci95(values)
        low, high = bootstrap_ci(values)
        paper = TABLE1.get((method, system), (None, None))
        rows.append(
            {
                "method": method,
                "system": system,
                "preset": preset,
                "total_steps": int(budget),
                "seeds": len(group),
                "seed_list": _seed_list(group["seed"]),
                "mauc_mean": mean,
                "mauc_ci95": half,
                "mauc_iqm": interquartile_mean(values),
                "mauc_iqm_low": low,
                "mauc_iqm_high": high,
                "inference_ms": float(group["ms"].median()),
                "env_steps": int(group["steps"].max()) if group["steps"].notna().any() else None,
                "paper_mauc": paper[0],
                "paper_ci95": paper[1],
            }
        )
    return pd.DataFrame(rows)


def _cell(row: pd.Series, latex: bool = False) -> str:
    pm = r" $\pm$ " if latex else " ± "
    ci = "" if pd.isna(row["mauc_ci95"]) else f"{pm}{row['mauc_ci95']:.2g}"
    return f"{row['mauc_mean']:.2f}{ci}"


def _iqm_cell(row: pd.Series) -> str:
    return f"{row['mauc_iqm']:.2f} [{row['mauc_iqm_low']:.2f}, {row['mauc_iqm_high']:.2f}]"


def table_markdown(table: pd.DataFrame) -> str:
    """Table 1 as Markdown: one line per row of :func:`table1`."""
    lines = [
        "| method | system | preset | budget | seeds | MAUC | IQM [bootstrap 95% CI] | ms "
        "| paper's Table 1 |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for _, row in table.iterrows():
        lines.append(
            f"| {row['method']} | {row['system']} | {row['preset']} | {row['total_steps']:,} | "
            f"{row['seeds']} | {_cell(row)} | {_iqm_cell(row)} | {row['inference_ms']:.3g} | "
            f"{published_cell(row['method'], row['system'])} |"
        )
    return "\n".join(lines) + "\n"


def table_latex(table: pd.DataFrame) -> str:
    """Table 1 as a LaTeX tabular: one line per row of :func:`table1`."""
    lines = [
        r"\begin{tabular}{lllrrrrrr}",
        r"\toprule",
        r"method & system & preset & budget & seeds & MAUC & IQM [95\% CI] & ms & paper \\",
        r"\midrule",
    ]
    for _, row in table.iterrows():
        cells = [
            row["method"].replace("-", "{-}"),
            row["system"],
            row["preset"],
            f"{row['total_steps']:,}",
            str(row["seeds"]),
            _cell(row, latex=True),
            _iqm_cell(row),
            f"{row['inference_ms']:.3g}",
            published_cell(row["method"], row["system"], latex=True),
        ]
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def error_curves(runs: list[RunRecord]) -> pd.DataFrame:
    """Mean normalised error over the episodes alive at each time, per run (each run's
    ``test/curve.csv``): tidy table."""
    rows = []
    for r in runs:
        curve = pd.read_csv(
            r.paths.evaluation("test") / CURVE_TABLE, usecols=["step", "time", "norm_error"]
        )
        curve["method"], curve["system"], curve["seed"] = r.method, r.system, r.seed
        curve["preset"], curve["total_steps"] = r.preset, r.total_steps
        rows.append(curve)
    return pd.concat(rows, ignore_index=True) if rows else pd.DataFrame()


def _curve_styles(keys: list[tuple[Any, ...]]) -> dict[tuple[Any, ...], tuple[str, str]]:
    """(label, line style) of each (method, system, preset, total_steps) row in one panel.

    A method's rows (its variants, its presets and budgets) share its colour, each in another
    line style; the label adds the preset and budget where the method has more than one.
    """
    styles = {}
    for method in dict.fromkeys(_base(k[0]) for k in keys):
        own = [k for k in keys if _base(k[0]) == method]
        budgets = {(k[2], k[3]) for k in own}
        for i, key in enumerate(own):
            line = "--" if method == "cac-no-entropy" else "-"
            style = line if i == 0 else (":", "-.")[(i - 1) % 2]
            label = key[0] if len(budgets) == 1 else f"{key[0]} ({key[2]}, {key[3]:,} steps)"
            styles[key] = (label, style)
    return styles


def figure2(curves: pd.DataFrame, out: Path) -> list[Path]:
    """Normalised tracking error over time: mean and 95% band over the seeds of each table row,
    a panel per system."""
    from cac.eval.plots import plt, save_figure

    systems = _ordered(curves["system"].unique(), SYSTEM_ORDER)
    fig, axes = plt.subplots(1, len(systems), figsize=(4 * len(systems), 3.2), squeeze=False)
    for ax, system in zip(axes[0], systems, strict=True):
        rows = _rows(curves[curves["system"] == system])
        styles = _curve_styles([key for key, _ in rows])
        for key, m in rows:
            stats = m.groupby("time")["norm_error"].agg(["mean", "std", "count"]).reset_index()
            half = 1.96 * stats["std"].fillna(0) / np.sqrt(stats["count"])
            label, style = styles[key]
            colour = COLOURS.get(_base(key[0]), "C7")
            ax.plot(stats["time"], stats["mean"], style, color=colour, label=label)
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
    """Trajectories on one shared test reference (reference 0, error 0): the lowest seed of
    each table row."""
    from cac.eval.plots import plt, save_figure
    from cac.systems import make_system

    systems = _ordered({r.system for r in runs}, SYSTEM_ORDER)
    fig, axes = plt.subplots(1, len(systems), figsize=(4 * len(systems), 3.8), squeeze=False)
    for ax, system in zip(axes[0], systems, strict=True):
        spec = make_system(system).spec
        a, b = (spec.state_names[i] for i in spec.position_idx[:2])
        drawn_reference = False
        chosen: dict[tuple[Any, ...], RunRecord] = {}
        for r in sorted((r for r in runs if r.system == system), key=lambda r: r.seed):
            chosen.setdefault((r.method, r.system, r.preset, r.total_steps), r)
        keys = sorted(chosen, key=_row_key)
        styles = _curve_styles(keys)
        for key in keys:
            r = chosen[key]
            steps = pd.read_csv(r.paths.evaluation("test") / TRAJECTORY_TABLE)
            if not drawn_reference:
                ax.plot(steps[f"xref_{a}"], steps[f"xref_{b}"], "k--", lw=2, label="reference")
                drawn_reference = True
            label, style = styles[key]
            ax.plot(
                steps[f"x_{a}"],
                steps[f"x_{b}"],
                style,
                color=COLOURS.get(_base(r.method), "C7"),
                label=f"{label} (seed {r.seed})",
            )
        ax.set_title(system)
        ax.set_xlabel(a)
        ax.set_ylabel(b)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, out / "figure6_trajectories", ("png", "pdf"))


def pooling_markdown(table: pd.DataFrame) -> str:
    """What each row of ``table`` pools (seeds, preset, budget), and which (method, system)
    pairs were split into several rows."""
    lines = [
        "Rows are per (method, system, preset, budget): each pools the seeds below and nothing "
        "else, and two runs of one (system, method, seed, preset, budget) are refused. A method "
        "in brackets, `ppo [ppo.clip=0.1]`, is a variant: the fields where its runs depart "
        "from the preset. "
        "Env-steps: simulated steps of a run (every step counted, model data included), the "
        "largest of the row.",
        "",
        "| method | system | preset | budget | seeds | which seeds | env-steps |",
        "|---|---|---|---:|---:|---|---:|",
    ]
    for _, row in table.iterrows():
        steps = "–" if pd.isna(row["env_steps"]) else f"{int(row['env_steps']):,}"
        lines.append(
            f"| {row['method']} | {row['system']} | {row['preset']} | {row['total_steps']:,} | "
            f"{row['seeds']} | {row['seed_list']} | {steps} |"
        )
    split = [
        f"{method} on {system} ("
        + "; ".join(f"{r['preset']}, {r['total_steps']:,} steps" for _, r in group.iterrows())
        + ")"
        for (method, system), group in table.groupby(["method", "system"], sort=False)
        if len(group) > 1
    ]
    lines += [
        "",
        "Split into rows by preset or budget: " + ", ".join(split) + "."
        if split
        else "No method has runs of more than one preset or budget on one system.",
    ]
    return "\n".join(lines) + "\n"


def build_report(
    root: str | Path | Sequence[str | Path],
    out: str | Path,
    complete: bool = False,
    progress: bool = False,
) -> dict[str, Any]:
    """Write Table 1 (md, csv, tex), Figures 2 and 6 (png, pdf) and a README of the setup,
    from the runs under ``root`` (a directory, or several: e.g. sweeps run side by side).

    A run scored before its ``test/`` held the figures' tables counts in Table 1 and is left
    out of the figures, or with ``complete`` gets them first from a checked re-evaluation
    (:func:`cac.runs.complete_figure_tables`, seconds a run); a run that fails the check stays
    out of the figures, listed with the reason in the README and under ``not_completed``.
    """
    import torch

    import cac
    from cac.eval.banks import BANKS, bank_seed

    roots = [root] if isinstance(root, str | Path) else list(root)
    out = Path(out)
    runs, unfinished = [], []
    for directory in roots:
        found, left = find_runs(directory)
        runs += found
        unfinished += left
    where = ", ".join(f"`{d}`" for d in roots)
    if not runs:
        raise ValueError(f"no finished runs (summary.json) under {where.replace('`', '')}")
    # Completion first, so that a failure leaves the report as it was.
    completed: dict[str, float] = {}
    refused: dict[str, str] = {}
    if complete:
        lacking = [r for r in runs if not has_figure_tables(r.path)]
        for r in tqdm(lacking, desc="complete figure tables", disable=not progress):
            try:
                completed[str(r.path)] = complete_figure_tables(r.path)
            except (OSError, RuntimeError, ValueError) as e:
                refused[str(r.path)] = str(e)
    out.mkdir(parents=True, exist_ok=True)
    table = table1(runs)
    atomic_write(out / "table1.csv", lambda p: table.to_csv(p, index=False))
    markdown = table_markdown(table)
    write_text(out / "table1.md", markdown)
    write_text(out / "table1.tex", table_latex(table))
    drawn = [r for r in runs if has_figure_tables(r.path)]
    curves = error_curves(drawn)
    atomic_write(out / "figure2_curves.csv", lambda p: curves.to_csv(p, index=False))
    figures = [*figure2(curves, out), *figure6(drawn, out)] if drawn else []
    systems = _ordered({r.system for r in runs}, SYSTEM_ORDER)
    shape = BANKS["test"]
    undrawn = len(runs) - len(drawn)
    lines = [
        "# Table 1 and Figures 2 and 6",
        "",
        f"Built from {len(runs)} finished runs under {where}"
        + (f" ({len(unfinished)} unfinished, left out)" if unfinished else "")
        + "."
        + (
            f" {undrawn} of them lack `test/{CURVE_TABLE}` or `test/{TRAJECTORY_TABLE}` (scored "
            "before they were written) and are left out of the figures only; `cac report "
            "--complete` re-evaluates them to write these."
            if undrawn
            else ""
        )
        + (
            f" {len(completed)} runs got them from `--complete` (re-evaluated test MAUC within "
            f"{max(completed.values()):.1e} of the recorded, relative)."
            if completed
            else ""
        ),
        "",
        *(f"- not completed: `{path}`: {why}" for path, why in sorted(refused.items())),
        *([""] if refused else []),
        f"MAUC on each system's fixed test bank ({shape.references} references × "
        f"{shape.errors} initial errors, bank seeds "
        + ", ".join(f"{s}: {bank_seed(s, 'test')}" for s in systems)
        + "), deterministic actions; the policy of each run chosen on its validation bank. "
        "Mean ± 1.96·s/√n over seeds (n = seeds), then the interquartile mean with a "
        "percentile-bootstrap 95% interval. ms: median single-state inference time, one thread. "
        "Budget: the run's `total_steps`. The last column is the paper's Table 1 as published "
        "(the authors' budgets, 15M–93M steps, and their own 10 × 10 episodes, not these banks).",
        "",
        markdown,
        pooling_markdown(table),
        "Figure 2 draws the mean over the seeds of each row, Figure 6 the lowest seed of each "
        "row; a method with several rows on one system is labelled with their presets and "
        "budgets.",
        "",
        f"Versions: cac {cac.__version__}, torch {torch.__version__}, "
        f"python {platform.python_version()}, {platform.platform()}.",
        "",
    ]
    if drawn:
        lines += [
            "![Figure 2](figure2_tracking_error.png)",
            "",
            "![Figure 6](figure6_trajectories.png)",
            "",
        ]
    write_text(out / "README.md", "\n".join(lines))
    return {
        "runs": len(runs),
        "unfinished": [str(u) for u in unfinished],
        "left_out_of_figures": sorted({str(r.path) for r in runs} - {str(r.path) for r in drawn}),
        "completed": completed,
        "not_completed": refused,
        "files": sorted(
            str(p)
            for p in [
                *figures,
                *(out / n for n in ("table1.md", "table1.csv", "table1.tex", "README.md")),
            ]
        ),
    }
