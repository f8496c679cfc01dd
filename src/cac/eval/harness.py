"""Run any controller over an evaluation bank and return tidy tables (SPEC §10)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

import pandas as pd
import torch
from torch import Tensor
from tqdm.auto import tqdm

from cac.eval.banks import EvalBank
from cac.eval.controllers import Controller
from cac.eval.metrics import clustered_mean_ci95, mauc, mean_ci95, normalised_error
from cac.io import atomic_write
from cac.sim.tracking import Observation, TrackingEnv
from cac.systems.base import ControlAffineSystem


@dataclass(frozen=True)
class Rollout:
    """Closed-loop trajectories of every episode of a bank, padded to L_max + 1 states.

    Entries past an episode's end repeat frozen values and are excluded from every metric.
    """

    x: Tensor
    """(E, L + 1, n) states."""
    x_ref: Tensor
    """(E, L + 1, n) reference states at the same index."""
    u: Tensor
    """(E, L, m) applied controls."""
    error_norm: Tensor
    """(E, L + 1) ‖xₜ − x*ₜ‖ (angles wrapped)."""
    steps: Tensor
    """(E,) executed steps T."""
    terminated: Tensor
    """(E,) bool: the episode left the box."""
    length: Tensor
    """(E,) its reference's length L."""


def visited_states(
    bank: EvalBank, r: Rollout, count: int, generator: torch.Generator
) -> Observation:
    """Up to ``count`` of the observations (x, x*, u*, t) at which the controller acted in
    rollout ``r`` of ``bank``, drawn without replacement: (count, ·) fields."""
    k = torch.arange(r.u.shape[1])
    acted = k[None, :] < r.steps[:, None]
    episode, step = acted.nonzero(as_tuple=True)
    pick = torch.randperm(episode.shape[0], generator=generator)[:count]
    episode, step = episode[pick], step[pick]
    x_ref, u_ref = bank.references.at(bank.ref_index[episode], step)
    t = (step.float() / bank.references.max_steps)[:, None]
    return Observation(r.x[episode, step], x_ref, u_ref, t)


def bank_env(system: ControlAffineSystem, bank: EvalBank) -> tuple[TrackingEnv, Observation]:
    """An environment placed at the start of every episode of ``bank``, and its observation."""
    if bank.system != system.name:
        raise ValueError(f"bank is for {bank.system!r}, not {system.name!r}")
    env = TrackingEnv(system, bank.episodes, references=bank.references, autoreset=False)
    return env, env.reset_to(bank.ref_index, bank.x_err)


def rollout(
    system: ControlAffineSystem, controller: Controller, bank: EvalBank, progress: bool = False
) -> Rollout:
    """Run ``controller`` deterministically over every episode of ``bank`` as one batch."""
    env, obs = bank_env(system, bank)
    assert env.state is not None  # bank_env placed every episode
    length = env.state.length
    xs, x_refs = [obs.x], [obs.x_ref]
    us: list[Tensor] = []
    errors = [system.state_error(obs.x, obs.x_ref).norm(dim=-1)]
    alive = torch.ones(bank.episodes, dtype=torch.bool)
    steps = torch.zeros(bank.episodes, dtype=torch.long)
    terminated = torch.zeros(bank.episodes, dtype=torch.bool)
    max_steps = int(length.max())
    with torch.no_grad():
        for _ in tqdm(range(max_steps), desc="evaluate", disable=not progress, leave=False):
            out = env.step(controller(obs))
            # Finished episodes keep their last values so that padding never enters a metric.
            a = alive[:, None]
            xs.append(torch.where(a, out.obs.x, xs[-1]))
            x_refs.append(torch.where(a, out.obs.x_ref, x_refs[-1]))
            us.append(torch.where(a, out.u, us[-1] if us else out.u))
            errors.append(torch.where(alive, out.error.norm(dim=-1), errors[-1]))
            steps += alive.long()
            terminated |= alive & out.terminated
            alive &= ~(out.terminated | out.truncated)
            obs = out.obs
            if not bool(alive.any()):
                break
    return Rollout(
        torch.stack(xs, 1),
        torch.stack(x_refs, 1),
        torch.stack(us, 1),
        torch.stack(errors, 1),
        steps,
        terminated,
        length,
    )


@dataclass(frozen=True)
class Evaluation:
    """Tidy results of one controller on one bank."""

    episodes: pd.DataFrame
    """One row per episode: reference, error index, steps, length, terminated, mauc."""
    steps: pd.DataFrame
    """One row per episode and executed step t = 0 … T: time, normalised error, x, x*, u."""
    rollout: Rollout

    @property
    def mauc_mean(self) -> float:
        return mean_ci95(self.episodes["mauc"].to_numpy())[0]

    @property
    def mauc_ci95(self) -> float | None:
        """Half-width of the 95% interval, clustered by reference (SPEC §13.3)."""
        scores, refs = self.episodes["mauc"].tolist(), self.episodes["reference"].tolist()
        return clustered_mean_ci95(scores, refs)[1]


def evaluate(
    system: ControlAffineSystem, controller: Controller, bank: EvalBank, progress: bool = False
) -> Evaluation:
    """Roll ``controller`` out on ``bank`` and tabulate per-episode MAUC and per-step data."""
    r = rollout(system, controller, bank, progress)
    norm_err = normalised_error(r.error_norm)
    scores = mauc(norm_err, r.steps, r.length, system.dt)
    errors = bank.episodes // bank.references.size
    episode = torch.arange(bank.episodes)
    episodes = pd.DataFrame(
        {
            "episode": episode.numpy(),
            "reference": bank.ref_index.numpy(),
            "initial_error": (episode % max(errors, 1)).numpy(),
            "steps": r.steps.numpy(),
            "length": r.length.numpy(),
            "terminated": r.terminated.numpy(),
            "initial_error_norm": r.error_norm[:, 0].numpy(),
            "final_norm_error": norm_err.gather(1, r.steps[:, None]).squeeze(1).numpy(),
            "mauc": scores.numpy(),
        }
    )
    return Evaluation(episodes, _step_table(system, r, norm_err), r)


STEP_TABLE_REFERENCES = 10
"""``steps.csv`` holds the episodes of the first 10 references of a bank: every step of the
1000-episode test bank would be tens of MB a run."""

CURVE_TABLE = "curve.csv"
"""Mean normalised error at each step over every episode of the bank (Figure 2), a few kB."""

TRAJECTORY_TABLE = "trajectory.csv"
"""Every step of the episode at reference 0 and initial error 0 (Figure 6), tens of kB: with
:data:`CURVE_TABLE`, what a report draws, small enough to keep with the run in git."""


def error_curve(steps: pd.DataFrame) -> pd.DataFrame:
    """Mean normalised error over the episodes alive at each step of a step table: columns
    ``step``, ``time``, ``norm_error`` and ``episodes`` (how many were alive)."""
    return steps.groupby("step", as_index=False).agg(
        time=("time", "first"),
        norm_error=("norm_error", "mean"),
        episodes=("episode", "size"),
    )


def example_episode(result: Evaluation) -> pd.DataFrame:
    """The step table of ``result``'s episode at reference 0 and initial error 0."""
    ep = result.episodes
    first = ep[(ep["reference"] == 0) & (ep["initial_error"] == 0)]["episode"]
    if first.empty:
        raise ValueError(
            "the evaluation has no episode at reference 0 and initial error 0, the one "
            f"{TRAJECTORY_TABLE} holds: a bank must start with that episode"
        )
    return result.steps[result.steps["episode"] == int(first.iloc[0])].reset_index(drop=True)


def save_figure_tables(out: str | Path, result: Evaluation) -> Path:
    """Write :data:`CURVE_TABLE` and :data:`TRAJECTORY_TABLE` of ``result`` to ``out``."""
    return _save_tables(out, _figure_tables(result))


def save_evaluation(out: str | Path, result: Evaluation) -> Path:
    """Write ``episodes.csv`` (every episode), ``steps.csv`` (every step of the episodes of
    the first :data:`STEP_TABLE_REFERENCES` references) and the figures' tables
    (:func:`save_figure_tables`) of ``result`` to ``out``, each atomically."""
    shown = result.episodes["episode"][result.episodes["reference"] < STEP_TABLE_REFERENCES]
    tables = {
        "episodes.csv": result.episodes,
        "steps.csv": result.steps[result.steps["episode"].isin(shown)],
        **_figure_tables(result),  # before anything is written: it may refuse the bank
    }
    return _save_tables(out, tables)


def _figure_tables(result: Evaluation) -> dict[str, pd.DataFrame]:
    return {CURVE_TABLE: error_curve(result.steps), TRAJECTORY_TABLE: example_episode(result)}


def _save_tables(out: str | Path, tables: dict[str, pd.DataFrame]) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for name, table in tables.items():
        atomic_write(out / name, partial(table.to_csv, index=False))
    return out


def _step_table(system: ControlAffineSystem, r: Rollout, norm_err: Tensor) -> pd.DataFrame:
    count, columns = r.error_norm.shape
    t = torch.arange(columns)
    keep = (t[None, :] <= r.steps[:, None]).flatten().numpy()
    data: dict[str, object] = {
        "episode": torch.arange(count).repeat_interleave(columns).numpy(),
        "step": t.repeat(count).numpy(),
        "time": (t * system.dt).repeat(count).numpy(),
        "norm_error": norm_err.flatten().numpy(),
    }
    for i, name in enumerate(system.spec.state_names):
        data[f"x_{name}"] = r.x[:, :, i].flatten().numpy()
        data[f"xref_{name}"] = r.x_ref[:, :, i].flatten().numpy()
    # u_t is the control applied from step t; the last state has none, NaN marks that in the table.
    u = torch.cat((r.u, torch.full((count, 1, system.m), float("nan"))), dim=1)
    for j, name in enumerate(system.spec.control_names):
        data[f"u_{name}"] = u[:, :, j].flatten().numpy()
    return pd.DataFrame(data)[keep].reset_index(drop=True)
