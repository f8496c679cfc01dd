"""The TurtleBot3 sim-to-real protocol: nominal training, evaluation on drawn "real" robots.

Controllers are trained on the nominal identified constants c₁, c₂, c₃. Each "real" robot
draw scales every constant by an independent factor ~ U(0.9, 1.1), adds Gaussian actuator noise
of std 0.02·half-width(U), and delays the whole command u = u* + δu by k ~ U{0, 1} control
steps (0 or 0.1 s: ``command_delay`` of :mod:`cac.eval.perturb`, an actuation latency, which on
the TurtleBot delays mostly the feed-forward u*).
On each draw the paper's real-robot test is run: one hand-made reference (20 s) started from
five initial offsets around its first state.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from cac.eval.banks import EvalBank
from cac.eval.harness import evaluate
from cac.eval.metrics import clustered_mean_ci95
from cac.eval.perturb import Perturbation, perturb
from cac.io import atomic_write, write_text
from cac.runs import load_controller, load_run_config, refuse_duplicates, run_label
from cac.sim.references import pattern_references
from cac.systems import make_system

CONSTANT_SPREAD = 0.1
NOISE = 0.02
DELAYS = (0, 1)
OFFSETS = torch.tensor(
    [
        [0.1, 0.0, 0.0],
        [-0.1, 0.0, 0.0],
        [0.0, 0.1, 0.0],
        [0.0, -0.1, 0.0],
        [0.0, 0.0, math.pi / 8],
    ]
)
"""The five initial offsets (p_x m, p_y m, θ rad) around the reference's first state."""


def real_robot(draw: int, seed: int = 0) -> Perturbation:
    """The ``draw``-th "real" TurtleBot3 around the nominal model."""
    rng = np.random.default_rng([seed, draw])
    factors = rng.uniform(1 - CONSTANT_SPREAD, 1 + CONSTANT_SPREAD, 3)
    return Perturbation(
        params={f"c{i + 1}": float(f) for i, f in enumerate(factors)},
        noise=NOISE,
        command_delay=int(rng.choice(DELAYS)),
        seed=draw,
    )


def protocol_bank(pattern: str = "sine", seed: int = 0) -> EvalBank:
    """One hand-made reference and the five initial offsets around its start."""
    system = make_system("turtlebot")
    refs = pattern_references(system, pattern, 1, torch.Generator().manual_seed(seed))
    return EvalBank(system.name, "sim2real", refs, torch.zeros(5, dtype=torch.long), OFFSETS)


def sim_to_real(
    runs: list[str], out: str | Path, draws: int = 10, pattern: str = "sine", seed: int = 0
) -> dict[str, Any]:
    """MAUC of every run on ``draws`` real-robot draws; writes sim2real.{csv,md,png}.

    Raises ``ValueError`` before evaluating anything when a run is not a TurtleBot run or two
    of ``runs`` are one run (the mean over a method's runs would count its seed twice).
    """
    configs = [load_run_config(run) for run in runs]
    for run, config in zip(runs, configs, strict=True):
        if config.system != "turtlebot":
            raise ValueError(f"{run} is a {config.system} run; the protocol is for the turtlebot")
    refuse_duplicates(zip(runs, configs, strict=True))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    system = make_system("turtlebot")
    bank = protocol_bank(pattern, seed)
    rows: list[dict[str, Any]] = []
    trajectories: dict[str, Any] = {}
    for run, config in zip(runs, configs, strict=True):
        method = run_label(config)
        for draw in [-1, *range(draws)]:
            perturbation = Perturbation() if draw < 0 else real_robot(draw, seed)
            plant, controller = perturb(system, load_controller(run, config), perturbation)
            result = evaluate(plant, controller, bank)
            rows.append(
                {
                    "run": str(run),
                    "method": method,
                    "seed": config.seed,
                    "preset": config.preset,
                    "total_steps": config.total_steps,
                    "robot": "nominal" if draw < 0 else f"draw {draw}",
                    "mauc": result.mauc_mean,
                    "final_error": float(result.episodes["final_norm_error"].mean()),
                }
            )
            if draw == 0:
                # One panel per row of the table: a method at each preset and budget.
                row = f"{method} ({config.preset}, {config.total_steps:,} steps)"
                trajectories.setdefault(row, result.rollout)
    frame = pd.DataFrame(rows)
    atomic_write(out / "sim2real.csv", lambda p: frame.to_csv(p, index=False))
    lines = [
        f"TurtleBot3 sim-to-real ({pattern} reference, 5 initial offsets, 20 s): MAUC on the "
        f"nominal model, and its mean over the runs and {draws} drawn robots (constants "
        f"×U(0.9, 1.1), actuator noise {NOISE}·U, the command delayed 0 or 1 step). Every run "
        "meets "
        "the same robots, so the runs × robots values are not independent; the two 95% "
        "half-widths (1.96·s/√n) are over the runs' means (n = runs: the training seeds, the "
        "robots held fixed) and over the robots' means (n = draws: the robots, the seeds held "
        "fixed). A row pools the runs of one method, preset and budget.",
        "",
        "| method | preset | budget | runs | nominal | drawn robots | ± over seeds "
        "| ± over robots |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    keys = ["method", "preset", "total_steps"]
    for (method, preset, budget), group in frame.groupby(keys, sort=False):
        nominal = group[group["robot"] == "nominal"]["mauc"].mean()
        drawn = group[group["robot"] != "nominal"]
        mauc = drawn["mauc"].to_numpy(copy=True)  # writable, as torch wants
        mean, over_seeds = clustered_mean_ci95(mauc, drawn["run"].factorize()[0])
        _, over_robots = clustered_mean_ci95(mauc, drawn["robot"].factorize()[0])
        lines.append(
            f"| {method} | {preset} | {budget:,} | {group['run'].nunique()} | {nominal:.2f} "
            f"| {mean:.2f} | {_half(over_seeds)} | {_half(over_robots)} |"
        )
    table = "\n".join(lines)
    write_text(out / "sim2real.md", table + "\n")
    _plot(trajectories, bank, out / "sim2real.png")
    return {"table": table, "files": [str(out / f"sim2real.{e}") for e in ("csv", "md", "png")]}


def _half(half: float | None) -> str:
    return "–" if half is None else f"{half:.2f}"


def _plot(trajectories: dict[str, Any], bank: EvalBank, path: Path) -> None:
    from cac.eval.plots import plt, save_figure

    fig, axes = plt.subplots(1, max(len(trajectories), 1), figsize=(4.5 * len(trajectories), 4))
    axes = np.atleast_1d(axes)
    ref = bank.references.x[0, : int(bank.references.length[0]) + 1]
    for ax, (method, r) in zip(axes, trajectories.items(), strict=False):
        ax.plot(ref[:, 0], ref[:, 1], "k--", lw=2, label="reference")
        for e in range(r.x.shape[0]):
            steps = int(r.steps[e]) + 1
            ax.plot(r.x[e, :steps, 0], r.x[e, :steps, 1], lw=1)
        ax.set_title(f"{method}: real-robot draw 0")
        ax.set_xlabel("p_x (m)")
        ax.set_ylabel("p_y (m)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
