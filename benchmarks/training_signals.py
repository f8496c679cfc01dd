"""Two training signals of CAC checked on a partly trained `quick` run: the value bootstrapped at
a truncation, and the weight α(r) of the CMG's entropy term.

    python benchmarks/training_signals.py --systems car,quadrotor --updates 60 \
        --out benchmarks/results

Trains CAC's `quick` preset (seed 0) for ``--updates`` updates in a temporary directory, collects
one more rollout with the run's own collector, and measures on it:

- **Truncation.** GAE bootstraps γ·V(s′) at a truncated step, s′ the state the last step reached,
  whose time feature t = L/L_max no state the critic trains on carries (the episode resets
  there). Were V(s′) an extrapolation, the TD errors r + γV(s′) − V(s) of the truncated steps
  would stand out: the table compares them, and the step |V(s′) − V(s)|, with those of the
  steps inside an episode.
- **α(r).** The CMG loss weighs the entropy by α(r) = β_M·e^{−r} with r at (x_k, x*_k) under the
  CMG as it stands at each step (``CACAlgorithm._cmg_phase``); SPEC §7 says "r the CAC reward at
  that sample", and the reward the rollout was labelled with is r at (x_{k+1}, x*_{k+1}) under
  the previous phase's metric. The table compares the two, before and after one phase of the
  preset's CMG steps on this rollout.

Writes ``OUT/training_signals.{md,json}``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any, cast

import torch
from torch import Tensor

from cac.algos.cac import CACAlgorithm
from cac.algos.loop import SeedGroup, Trainer
from cac.algos.presets import preset_config
from cac.rl.ppo import collect
from cac.rl.storage import Rollout
from cac.runtime import machine_info, write_report
from cac.sim.rewards import RewardForm, metric_reward_from
from cac.sim.tracking import Observation


def truncation_values(algorithm: CACAlgorithm, rollout: Rollout) -> dict[str, float]:
    """The TD error δ = r + γV(s′) − V(s) and the step |V(s′) − V(s)| of the truncated steps
    against those of the steps inside an episode (neither truncated nor terminated)."""
    gamma = algorithm.config.ppo.gamma
    rewards = algorithm.label(rollout).rewards
    critic = algorithm.ppo.critic
    with torch.no_grad():
        values, reached = (critic(Observation(*o)) for o in (rollout.obs, rollout.final_obs))
    td = (rewards + gamma * reached - values).abs()
    step = (reached - values).abs()
    truncated, inside = rollout.truncated, ~(rollout.truncated | rollout.terminated)
    return {
        "truncated_steps": int(truncated.sum()),
        "t_reached_max": float(rollout.final_obs.t[truncated].max()),
        "V_reached_mean": float(reached[truncated].mean()),
        "td_truncated": float(td[truncated].mean()),
        "td_inside": float(td[inside].mean()),
        "step_truncated": float(step[truncated].mean()),
        "step_inside": float(step[inside].mean()),
    }


def _compare(a: Tensor, b: Tensor) -> tuple[float, float]:
    """Mean relative difference |a − b|/b and the correlation of a and b."""
    correlation = torch.corrcoef(torch.stack([a, b]))[0, 1]
    return float(((a - b).abs() / b).mean()), float(correlation)


def entropy_weights(algorithm: CACAlgorithm, rollout: Rollout) -> dict[str, float]:
    """α/β_M as the loss computes it (before and after one CMG phase) and of the labels."""
    c = algorithm.config.cac
    form = cast(RewardForm, c.reward_form)
    x = rollout.obs.x.reshape(-1, rollout.obs.x.shape[-1])
    error = algorithm.system.state_error(x, rollout.obs.x_ref.reshape(x.shape))

    def live() -> Tensor:
        return torch.exp(-metric_reward_from(error, algorithm.reward_metric(x), form))

    labelled = torch.exp(-algorithm.label(rollout).rewards.reshape(-1))
    before = live()
    algorithm._cmg_phase(rollout, c.cmg_steps)
    after = live()
    rows: dict[str, float] = {
        "alpha_labelled_mean": float(labelled.mean()),
        "alpha_labelled_min": float(labelled.min()),
        "alpha_labelled_max": float(labelled.max()),
        "alpha_live_mean": float(before.mean()),
    }
    for name, (a, b) in {
        "live_vs_labelled": (before, labelled),
        "phase_drift": (after, before),
        "after_phase_vs_labelled": (after, labelled),
    }.items():
        rows[f"{name}_relative"], rows[f"{name}_correlation"] = _compare(a, b)
    return rows


def measure(system: str, updates: int) -> dict[str, Any]:
    config = preset_config("cac", system, "quick", seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(config, Path(tmp) / "run", progress=False, log=lambda *_: None)
        try:
            trainer.train(max_updates=updates)
            algorithm = cast(CACAlgorithm, trainer.algorithm)
            group = SeedGroup([trainer])
            rollout = collect(
                group.env,
                [algorithm.policy],
                group.buffer,
                [trainer.generators["actions"]],
                CACAlgorithm.learner_stack([algorithm]),
            )
            row: dict[str, Any] = {"system": system, "updates": trainer.state.iteration}
            row.update(truncation_values(algorithm, rollout))
            row.update(entropy_weights(algorithm, rollout))
        finally:
            trainer.close()
    return row


def table(rows: list[dict[str, Any]]) -> list[str]:
    out = [
        "| system | updates | truncated steps | t reached (max) | V(s′) truncated | "
        "mean abs TD error: truncated / inside | mean abs V(s′) − V(s): truncated / inside | "
        "α/β_M labelled (range) | live vs labelled: rel. diff, corr | "
        "one phase's drift: rel. diff, corr |",
        "|---|---:|---:|---:|---:|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r['system']} | {r['updates']} | {r['truncated_steps']} | "
            f"{r['t_reached_max']:.3f} | {r['V_reached_mean']:.2f} | "
            f"{r['td_truncated']:.3f} / {r['td_inside']:.3f} | "
            f"{r['step_truncated']:.3f} / {r['step_inside']:.3f} | {r['alpha_labelled_mean']:.3f} "
            f"({r['alpha_labelled_min']:.3f}–{r['alpha_labelled_max']:.3f}) | "
            f"{r['live_vs_labelled_relative']:.2%}, {r['live_vs_labelled_correlation']:.3f} | "
            f"{r['phase_drift_relative']:.2%}, {r['phase_drift_correlation']:.3f} |"
        )
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", default="car,quadrotor")
    parser.add_argument("--updates", type=int, default=60, help="updates trained before")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for system in args.systems.split(","):
        rows.append(measure(system, args.updates))
        print(table(rows)[-1], flush=True)
    command = "python benchmarks/training_signals.py " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    title = "Two training signals of CAC: the truncation bootstrap and α(r) (quick preset, seed 0)"
    print(
        write_report(args.out, "training_signals", title, table(rows), machine_info(command), rows)
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
