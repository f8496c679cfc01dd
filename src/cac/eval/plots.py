"""Figures that read evaluation results, and the one way every figure is saved."""

from __future__ import annotations

import os
from functools import partial
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.figure import Figure

from cac.eval.harness import Evaluation
from cac.io import atomic_write
from cac.systems.base import ControlAffineSystem


def plot_tracking(
    system: ControlAffineSystem,
    result: Evaluation,
    path: str | os.PathLike[str],
    title: str = "",
    max_episodes: int = 10,
) -> Path:
    """Save a PNG: the first two position coordinates of x* (dashed) and x (solid) for one
    episode per reference, and the normalised tracking error of every episode over time."""
    spec = system.spec
    i, j = spec.position_idx[0], spec.position_idx[1]
    episodes = result.episodes.groupby("reference").head(1).head(max_episodes)["episode"]
    fig, (ax_xy, ax_err) = plt.subplots(1, 2, figsize=(11, 4.5))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    r = result.rollout
    for c, e in enumerate(episodes):
        steps = int(r.steps[e]) + 1
        colour = colours[c % len(colours)]
        ax_xy.plot(r.x_ref[e, :steps, i], r.x_ref[e, :steps, j], "--", color=colour, lw=1)
        ax_xy.plot(r.x[e, :steps, i], r.x[e, :steps, j], "-", color=colour, lw=1.5)
        ax_xy.plot(r.x[e, 0, i], r.x[e, 0, j], "o", color=colour, ms=3)
    ax_xy.set_xlabel(spec.state_names[i])
    ax_xy.set_ylabel(spec.state_names[j])
    ax_xy.set_title("reference (dashed) vs actual (solid)")
    ax_xy.set_aspect("equal", adjustable="datalim")
    for _, ep in result.steps.groupby("episode"):
        ax_err.plot(ep["time"], ep["norm_error"], color="tab:blue", alpha=0.15, lw=0.8)
    ax_err.set_xlabel("time (s)")
    ax_err.set_ylabel("‖x − x*‖ / ‖x₀ − x*₀‖")
    ax_err.set_title(f"normalised tracking error, MAUC {result.mauc_mean:.2f}")
    fig.suptitle(title or spec.name)
    fig.tight_layout()

    return save_figure(fig, path, dpi=120)[0]


def save_figure(
    fig: Figure, path: str | os.PathLike[str], formats: tuple[str, ...] = ("png",), dpi: int = 150
) -> list[Path]:
    """Write ``fig`` atomically as ``path`` with each suffix in ``formats``, then close it."""
    base = Path(path).with_suffix("")
    try:
        return [
            # partial binds ext now (a lambda with a default argument defeats type inference).
            atomic_write(base.with_suffix(f".{ext}"), partial(fig.savefig, format=ext, dpi=dpi))
            for ext in formats
        ]
    finally:
        plt.close(fig)
