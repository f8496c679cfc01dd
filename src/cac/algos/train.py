"""Training runs of PPO and CAC (Algorithm 1) with checkpoints, resume and final evaluation.

A run directory holds::

    config.json        the resolved TrainConfig
    metrics.csv        one row per PPO update (validation MAUC where evaluated)
    checkpoint.pt      the latest resumable state (networks, optimisers, simulator, generators)
    best.pt            the policy (and CAC metric) with the best validation-bank MAUC
    policy.pt          that best policy alone, for ``cac certify`` and deployment
    metric.pt          CAC only: the metric of best.pt
    dynamics/          CAC only: the pre-trained model (``cac fit-dynamics`` layout)
    test/              the final evaluation of best.pt on the test bank (tables, plot)
    summary.json       final figures: test MAUC mean and CI, inference time, budget, wall time

Every file is written atomically; a killed run continues with ``resume=True`` from its last
checkpoint and, because every random draw comes from a saved generator, reaches the same result.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

from cac.algos.config import LEARNED, MODEL_BASED, TrainConfig, from_dict, to_dict
from cac.algos.fit_dynamics import (
    StepOnlySimulator,
    fit_dynamics,
    load_dynamics,
    save_dynamics,
)
from cac.certificates.ccm import closed_loop
from cac.certificates.losses import ccm_loss
from cac.certificates.metric import MetricGenerator, save_metric
from cac.certificates.rewards import MetricReward, metric_reward_from, tracking_reward
from cac.checkpoints import load_payload, save_payload
from cac.control.lqr import LQRController, RiccatiController
from cac.control.sdlqr import SDLQRController, fit_sdc, load_sdc, save_sdc
from cac.eval.banks import make_bank
from cac.eval.controllers import Controller
from cac.eval.harness import evaluate
from cac.eval.perturb import Perturbation, perturb
from cac.io import atomic_write, write_json
from cac.models.c3m import C3MController, C3MNetConfig, load_c3m, save_c3m
from cac.models.dynamics import LearnedSystem
from cac.models.policy import Critic, GaussianPolicy, PolicyConfig, PolicyController, save_policy
from cac.rl.ppo import PPO, collect, flatten
from cac.rl.storage import Rollout, RolloutBuffer
from cac.runtime import num_threads
from cac.sim.tracking import TrackingEnv
from cac.systems import make_system

CHECKPOINT_KIND = "cac-run-checkpoint"


def _streams(seed: int) -> dict[str, int]:
    """Independent seeds for every random consumer of a run."""
    names = ("env", "actions", "ppo", "cmg", "networks", "dynamics")
    states = np.random.SeedSequence(seed).generate_state(len(names))
    return {name: int(s) for name, s in zip(names, states, strict=True)}


def prepare_run_dir(out: Path, config: TrainConfig, resume: bool) -> None:
    """Create ``out`` and write its config; an existing run is resumed only with the same config."""
    out.mkdir(parents=True, exist_ok=True)
    saved = out / "config.json"
    if saved.is_file():
        if not resume:
            raise ValueError(f"{out} already holds a run; pass --resume or use another --out")
        if json.loads(saved.read_text()) != to_dict(config):
            raise ValueError(f"{out} holds a run with a different config; cannot resume it")
    write_json(saved, to_dict(config))


@dataclass
class RunState:
    """The mutable progress of a run, saved in every checkpoint."""

    iteration: int = 0
    env_steps: int = 0
    wall_seconds: float = 0.0
    best_mauc: float = float("inf")
    best_iteration: int = -1
    rows: list[dict[str, float]] = field(default_factory=list)


class Trainer:
    """One run of ``config`` in ``out``; :meth:`train` runs it to the budget and evaluates."""

    def __init__(
        self,
        config: TrainConfig,
        out: str | Path,
        resume: bool = False,
        progress: bool = True,
        log: Callable[[str], None] = print,
    ) -> None:
        self.config, self.out, self.progress, self.log = config, Path(out), progress, log
        prepare_run_dir(self.out, config, resume)
        seeds = _streams(config.seed)
        self.system = make_system(config.system)
        self.state = RunState()
        self.generators = {
            name: torch.Generator().manual_seed(seeds[name]) for name in ("actions", "ppo", "cmg")
        }
        torch.manual_seed(seeds["networks"])
        c = config.ppo
        self.cmg: MetricGenerator | None = None
        self.learned: LearnedSystem | None = None
        self.ppo: PPO | None = None
        reward = tracking_reward
        if config.algo == "c3m":
            c3m = config.c3m
            net = C3MNetConfig(config.system, c3m.hidden, c3m.width, c3m.explore_std)
            self.policy = C3MController(net, self.system)
            self.cmg = MetricGenerator.for_system(self.system, stochastic=False)
            parameters = [*self.policy.parameters(), *self.cmg.parameters()]
            self.c3m_optimiser = torch.optim.Adam(parameters, lr=c3m.lr)
        else:
            self.policy = GaussianPolicy(
                PolicyConfig(config.system, c.actor_hidden, c.init_std), self.system
            )
            self.ppo = PPO(self.policy, Critic(self.system, c.critic_hidden), c)
        if config.algo == "cac":
            self.cmg = MetricGenerator.for_system(self.system)
            self.cmg_optimiser = torch.optim.Adam(self.cmg.parameters(), lr=config.cac.cmg_lr)
            reward = MetricReward(self.cmg.M)
        self.env = TrackingEnv(self.system, c.num_envs, reward_fn=reward)
        self.buffer = RolloutBuffer(c.rollout_steps, c.num_envs, self.system.n, self.system.m)
        self.validation = make_bank(self.system, "validation")
        checkpoint = self.out / "checkpoint.pt"
        if resume and checkpoint.is_file():
            self._load_checkpoint(checkpoint)
            self.log(
                f"resumed {self.out} at update {self.state.iteration} "
                f"({self.state.env_steps} env-steps)"
            )
        else:
            if config.algo in MODEL_BASED:
                self._pretrain_dynamics(seeds["dynamics"])
            self.env.reset(seeds["env"])
        self._tensorboard = self._open_tensorboard()

    def _pretrain_dynamics(self, seed: int) -> None:
        dyn = self.config.cac.dynamics
        sim = StepOnlySimulator(self.system, dyn.num_envs)
        start = time.perf_counter()
        with num_threads(self.config.threads):
            result = fit_dynamics(dyn, sim, progress=self.progress)
        # Wall-clock figures of a run are end to end: the model fit is part of CAC's cost.
        self.state.wall_seconds += time.perf_counter() - start
        save_dynamics(self.out / "dynamics", dyn, result)
        self.learned = LearnedSystem(self.system.spec, result.model.eval())
        for p in self.learned.model.parameters():
            p.requires_grad_(False)
        self.state.env_steps += sim.steps_taken
        self.log(
            f"dynamics: held-out MSE {result.metrics['heldout_mse']:.3g} "
            f"({sim.steps_taken} simulated steps, counted in the budget)"
        )

    def _cmg_phase(self, rollout: Rollout, steps: int) -> dict[str, float]:
        """``steps`` CMG gradient steps on states of ``rollout`` under the frozen policy."""
        assert self.cmg is not None and self.learned is not None
        c = self.config.cac
        obs = flatten(rollout.obs)
        parts: dict[str, float] = {}
        for _ in range(steps):
            size = obs.x.shape[0]
            idx = torch.randint(size, (min(c.cmg_batch, size),), generator=self.generators["cmg"])
            x, x_ref, u_ref, t = (f[idx] for f in obs)
            loop = closed_loop(self.learned, x, x_ref, u_ref, self.policy.mean, t).detached()
            error = self.system.state_error(x, x_ref)
            with torch.no_grad():
                M_reward = self.cmg.M(x)
            loss = ccm_loss(
                self.cmg.sampler(x, self.generators["cmg"]),
                loop,
                x,
                error,
                c.ccm,
                entropy=self.cmg.entropy(x) if c.cmg_entropy else None,
                M_reward=M_reward,
                generator=self.generators["cmg"],
            )
            if not torch.isfinite(loss.total):
                raise RuntimeError("the CMG loss became non-finite; lower cac.cmg_lr")
            self.cmg_optimiser.zero_grad(set_to_none=True)
            loss.total.backward()
            torch.nn.utils.clip_grad_norm_(self.cmg.parameters(), 10.0)
            self.cmg_optimiser.step()
            parts = {f"cmg_{k}": float(v.detach()) for k, v in loss.parts.items()}
            parts["cmg_loss"] = float(loss.total.detach())
        return parts

    def _c3m_round(self, rollout: Rollout) -> dict[str, float]:
        """Gradient steps on Eq. (9) (no entropy) for the C3M controller and metric jointly."""
        assert self.cmg is not None and self.learned is not None
        c = self.config.c3m
        obs = flatten(rollout.obs)
        parts: dict[str, float] = {}
        for _ in range(c.grad_steps):
            size = obs.x.shape[0]
            idx = torch.randint(size, (min(c.batch, size),), generator=self.generators["cmg"])
            x, x_ref, u_ref, t = (f[idx] for f in obs)
            # u and K keep their graph: the controller learns through C_M.
            loop = closed_loop(self.learned, x, x_ref, u_ref, self.policy.mean, t)
            loss = ccm_loss(
                self.cmg.W,
                loop,
                x,
                self.system.state_error(x, x_ref),
                c.ccm,
                generator=self.generators["cmg"],
            )
            if not torch.isfinite(loss.total):
                raise RuntimeError("the C3M loss became non-finite; lower c3m.lr")
            self.c3m_optimiser.zero_grad(set_to_none=True)
            loss.total.backward()
            params = [*self.policy.parameters(), *self.cmg.parameters()]
            torch.nn.utils.clip_grad_norm_(params, 10.0)
            self.c3m_optimiser.step()
            parts = {f"c3m_{k}": float(v.detach()) for k, v in loss.parts.items()}
            parts["c3m_loss"] = float(loss.total.detach())
        return parts

    def _relabel(self, rollout: Rollout) -> Rollout:
        """Rewards of ``rollout`` under the current (just updated, now frozen) metric."""
        assert self.cmg is not None
        final = flatten(rollout.final_obs)
        error = self.system.state_error(final.x, final.x_ref)
        with torch.no_grad():
            rewards = metric_reward_from(error, self.cmg.M(final.x))
        return rollout._replace(rewards=rewards.reshape(rollout.rewards.shape))

    def _validate(self) -> float:
        result = evaluate(self.system, PolicyController(self.policy), self.validation)
        self.policy.train()
        return result.mauc_mean

    def train(self, max_updates: int | None = None) -> dict[str, Any]:
        """Train to the budget (or ``max_updates`` more updates, to simulate an interruption)."""
        c, s = self.config, self.state
        per_update = c.steps_per_update
        bar = tqdm(
            total=c.total_steps,
            initial=s.env_steps,
            unit="step",
            unit_scale=True,
            desc=f"{c.algo} {c.system} seed {c.seed}",
            disable=not self.progress,
        )
        done_now = 0
        with num_threads(c.threads):
            while s.env_steps + per_update <= c.total_steps:
                if max_updates is not None and done_now >= max_updates:
                    bar.close()
                    return {"interrupted": True, "iteration": s.iteration}
                start = time.perf_counter()
                row = self._update()
                s.wall_seconds += time.perf_counter() - start
                row["wall_seconds"] = s.wall_seconds
                last = s.env_steps + per_update > c.total_steps
                if s.iteration % c.eval_every == 0 or last:
                    row["validation_mauc"] = self._validate()
                    if row["validation_mauc"] < s.best_mauc:
                        s.best_mauc, s.best_iteration = row["validation_mauc"], s.iteration
                        self._save_best()
                s.rows.append(row)
                self._write_metrics()
                if s.iteration % c.checkpoint_every == 0 or last:
                    self._save_checkpoint()
                done_now += 1
                bar.update(per_update)
                post = {"steps/s": f"{s.env_steps / max(s.wall_seconds, 1e-9):.3g}"}
                validated = [r["validation_mauc"] for r in s.rows if "validation_mauc" in r]
                if validated:
                    post["val MAUC"] = f"{validated[-1]:.3f}"
                    post["best"] = f"{s.best_mauc:.3f}"
                bar.set_postfix(post)
        bar.close()
        if self._tensorboard is not None:
            self._tensorboard.close()
        if s.iteration == 0 or s.best_iteration < 0:
            raise ValueError(
                f"total_steps {c.total_steps} leaves no PPO update "
                f"(one needs {per_update} steps after {s.env_steps} already spent)"
            )
        return self.finish()

    def _update(self) -> dict[str, float]:
        c, s = self.config, self.state
        rollout = collect(self.env, self.policy, self.buffer, self.generators["actions"])
        s.env_steps += rollout.steps
        row: dict[str, float] = {"iteration": s.iteration + 1, "env_steps": s.env_steps}
        if c.algo == "cac" and s.iteration % c.cac.ppo_updates_per_cmg == 0:
            steps = c.cac.cmg_steps + (c.cac.cmg_warmup_steps if s.iteration == 0 else 0)
            row.update(self._cmg_phase(rollout, steps))
            rollout = self._relabel(rollout)
        row["reward_mean"] = float(rollout.rewards.mean())
        row["terminated_fraction"] = float(rollout.terminated.float().mean())
        if self.ppo is None:
            row.update(self._c3m_round(rollout))
        else:
            row.update(self.ppo.update(rollout, self.generators["ppo"]))
        s.iteration += 1
        return row

    def _write_metrics(self) -> None:
        frame = pd.DataFrame(self.state.rows)
        atomic_write(self.out / "metrics.csv", lambda p: frame.to_csv(p, index=False))
        if self._tensorboard is not None:
            row = self.state.rows[-1]
            for name, value in row.items():
                if name not in ("iteration", "env_steps"):
                    self._tensorboard.add_scalar(name, value, row["env_steps"])
            self._tensorboard.flush()

    def _open_tensorboard(self):
        """A TensorBoard writer when the ``tensorboard`` package is installed, else None."""
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            return None
        # purge_step drops events a killed run wrote after its last checkpoint.
        return SummaryWriter(str(self.out / "tensorboard"), purge_step=self.state.env_steps)

    def _save_best(self) -> None:
        extra = {"iteration": self.state.iteration, "validation_mauc": self.state.best_mauc}
        if isinstance(self.policy, C3MController):
            save_c3m(self.out / "policy.pt", self.policy, extra)
        else:
            save_policy(self.out / "policy.pt", self.policy, extra)
        if self.cmg is not None:
            save_metric(self.out / "metric.pt", self.cmg, extra)

    def _save_checkpoint(self) -> None:
        s = self.state
        payload = {
            "config": to_dict(self.config),
            "run": {
                "iteration": s.iteration,
                "env_steps": s.env_steps,
                "wall_seconds": s.wall_seconds,
                "best_mauc": s.best_mauc,
                "best_iteration": s.best_iteration,
                "rows": s.rows,
            },
            "env": self.env.state_dict(),
            "generators": {k: g.get_state() for k, g in self.generators.items()},
        }
        if self.ppo is not None:
            payload["ppo"] = self.ppo.state_dict()
        else:
            payload["controller"] = self.policy.state_dict()
            payload["c3m_optimiser"] = self.c3m_optimiser.state_dict()
        if self.cmg is not None:
            payload["cmg"] = self.cmg.state_dict()
        if self.config.algo == "cac":
            payload["cmg_optimiser"] = self.cmg_optimiser.state_dict()
        save_payload(self.out / "checkpoint.pt", CHECKPOINT_KIND, payload)

    def _load_checkpoint(self, path: Path) -> None:
        payload = load_checkpoint(path)
        if payload["config"] != to_dict(self.config):
            raise ValueError(f"{path} was written by a run with a different config")
        run = payload["run"]
        self.state = RunState(
            run["iteration"],
            run["env_steps"],
            run["wall_seconds"],
            run["best_mauc"],
            run["best_iteration"],
            list(run["rows"]),
        )
        try:
            if self.ppo is not None:
                self.ppo.load_state_dict(payload["ppo"])
            else:
                self.policy.load_state_dict(payload["controller"])
                self.c3m_optimiser.load_state_dict(payload["c3m_optimiser"])
            self.env.load_state_dict(payload["env"])
            for name, g in self.generators.items():
                g.set_state(payload["generators"][name])
            if self.cmg is not None:
                self.cmg.load_state_dict(payload["cmg"])
            if self.config.algo == "cac":
                self.cmg_optimiser.load_state_dict(payload["cmg_optimiser"])
        except (KeyError, RuntimeError, ValueError) as e:
            raise ValueError(f"{path} does not match this run ({e})") from None
        if self.config.algo in MODEL_BASED:
            self.learned = load_dynamics(self.out / "dynamics")
            for p in self.learned.model.parameters():
                p.requires_grad_(False)

    def finish(self) -> dict[str, Any]:
        """Evaluate the best policy on the test bank; write test/ and summary.json."""
        summary = evaluate_run(self.out, "test", write=True)
        summary.update(
            env_steps=self.state.env_steps,
            updates=self.state.iteration,
            wall_seconds=self.state.wall_seconds,
            env_steps_per_s=self.state.env_steps / max(self.state.wall_seconds, 1e-9),
            best_iteration=self.state.best_iteration,
            validation_mauc=self.state.best_mauc,
        )
        write_json(self.out / "summary.json", summary)
        return summary


def fit_model_based(
    config: TrainConfig,
    out: str | Path,
    resume: bool = False,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """A run of a controller with nothing to train beyond models fitted to data (LQR, SD-LQR).

    Writes config.json, dynamics/ (its data counted in ``env_steps``), for SD-LQR sdc.pt,
    test/ and summary.json, so that ``cac eval`` treats the directory like any other run.
    Resuming refits (the fit is deterministic and takes seconds to minutes).
    """
    out = Path(out)
    prepare_run_dir(out, config, resume)
    dyn = config.cac.dynamics
    start = time.perf_counter()
    system = make_system(config.system)
    sim = StepOnlySimulator(system, dyn.num_envs)
    with num_threads(config.threads):
        result = fit_dynamics(dyn, sim, progress=progress)
        save_dynamics(out / "dynamics", dyn, result)
        log(f"dynamics: held-out MSE {result.metrics['heldout_mse']:.3g}")
        if config.algo == "sd-lqr":
            c = config.sd_lqr
            learned = LearnedSystem(system.spec, result.model.eval())
            for p in learned.model.parameters():
                p.requires_grad_(False)
            sdc, metrics = fit_sdc(
                learned, result.train_states, c.hidden, c.steps, c.batch, c.lr, config.seed
            )
            save_sdc(out / "sdc.pt", sdc, metrics)
            log(f"SD-LQR factorisation: held-out relative error {metrics}")
    wall = time.perf_counter() - start
    summary = evaluate_run(out, "test", write=True)
    summary.update(env_steps=sim.steps_taken, wall_seconds=wall, env_steps_per_s=None)
    write_json(out / "summary.json", summary)
    return summary


def run_training(
    config: TrainConfig,
    out: str | Path,
    resume: bool = False,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train ``config`` in ``out`` (any algorithm) and return the final summary."""
    if config.algo in LEARNED:
        return Trainer(config, out, resume=resume, progress=progress, log=log).train()
    return fit_model_based(config, out, resume=resume, progress=progress, log=log)


def make_run_controller(run_dir: str | Path, config: TrainConfig) -> Controller:
    """The controller a run directory holds: its best policy, or LQR on its model."""
    from cac.models.policy import load_policy

    run_dir = Path(run_dir)
    if config.algo == "c3m":
        return PolicyController(load_c3m(run_dir / "policy.pt"))
    if config.algo in LEARNED:
        return PolicyController(load_policy(run_dir / "policy.pt"))
    if config.algo == "sd-lqr":
        return SDLQRController(
            load_dynamics(run_dir / "dynamics"), load_sdc(run_dir / "sdc.pt"), config.sd_lqr
        )
    return LQRController(load_dynamics(run_dir / "dynamics"), config.lqr)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A run checkpoint, loaded with ``weights_only=True``; clear errors for foreign files."""
    return load_payload(path, CHECKPOINT_KIND, "run")


def load_run_config(run_dir: str | Path) -> TrainConfig:
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no config.json)")
    return from_dict(TrainConfig, json.loads(path.read_text()))


def evaluate_run(
    run_dir: str | Path,
    bank: str = "test",
    write: bool = False,
    perturbation: Perturbation | None = None,
) -> dict[str, Any]:
    """MAUC mean and 95% CI of a run's controller on ``bank``, and its inference time.

    With ``perturbation`` the plant (not the reference, not the controller's model) is
    perturbed; see :mod:`cac.eval.perturb`.
    """
    from cac.eval.harness import bank_env, save_evaluation
    from cac.eval.plots import plot_tracking
    from cac.eval.timing import inference_time_ms

    run_dir = Path(run_dir)
    config = load_run_config(run_dir)
    system = make_system(config.system)
    controller = make_run_controller(run_dir, config)
    eval_bank = make_bank(system, bank)
    p = perturbation or Perturbation()
    plant, acting = perturb(system, controller, p)
    result = evaluate(plant, acting, eval_bank)
    summary = {
        "system": config.system,
        "algo": config.algo,
        "seed": config.seed,
        "preset": config.preset,
        "bank": bank,
        "episodes": eval_bank.episodes,
        "mauc_mean": result.mauc_mean,
        "mauc_ci95": result.mauc_ci95,
        "terminated_fraction": float(result.episodes["terminated"].mean()),
        "inference_ms": inference_time_ms(controller, bank_env(system, eval_bank)[1]),
    }
    if not p.is_nominal:
        summary["perturbation"] = dataclasses.asdict(p)
    if isinstance(controller, RiccatiController):
        # Riccati solves without a stabilising solution during the evaluation (kept visible).
        summary["riccati_fallbacks"] = controller.fallbacks
    if write:
        save_evaluation(run_dir / bank, result)
        plot_tracking(
            system,
            result,
            run_dir / bank / "tracking.png",
            f"{config.system}: {config.algo}, seed {config.seed}",
        )
    return summary
