"""The training loop every algorithm shares: budget, rollouts, validation, checkpoints, resume.

:func:`train` runs any registered algorithm into a run directory (:mod:`cac.rundir`). A
:class:`~cac.algos.base.RolloutAlgorithm` is driven by :class:`Trainer`; a
:class:`~cac.algos.base.FittedAlgorithm` by :func:`fit_run`. Every file is written atomically;
a killed run continues with ``resume=True`` from its last checkpoint and, because every random
draw comes from a saved generator, reaches the same result.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from cac.algos.base import Algorithm, FittedAlgorithm, RolloutAlgorithm
from cac.algos.config import TrainConfig, config_diff, replace, to_dict
from cac.algos.fit_dynamics import (
    FitResult,
    StepOnlySimulator,
    fit_dynamics,
    load_dynamics,
    save_dynamics,
)
from cac.algos.registry import algorithm_class
from cac.checkpoints import load_payload, save_payload
from cac.eval.banks import make_bank
from cac.eval.harness import evaluate
from cac.eval.scoring import score
from cac.io import CsvLog, write_json
from cac.models.dynamics import LearnedSystem
from cac.models.policy import PolicyController
from cac.rl.ppo import collect, split
from cac.rl.storage import Rollout, RolloutBuffer
from cac.rundir import RunLock, RunPaths, read_json, user_files
from cac.runtime import cpu_description, num_threads
from cac.sim.seeds import SeedEnvs
from cac.sim.tracking import NonFiniteAction, TrackingEnv
from cac.systems import make_system

CHECKPOINT_KIND = "cac-run-checkpoint"
LOOP_KEYS = ("config", "run", "env", "generators")
"""Top-level keys of a run checkpoint that belong to the loop, not to the algorithm."""

Log = Callable[[str], None]
Progress = Callable[[int], None]
"""Told the run's env-steps so far (budget units) after every update."""


def streams(seed: int) -> dict[str, int]:
    """Independent seeds for every random consumer of a run."""
    names = ("env", "actions", "ppo", "cmg", "networks", "dynamics")
    states = np.random.SeedSequence(seed).generate_state(len(names))
    return {name: int(s) for name, s in zip(names, states, strict=True)}


def prepare_run_dir(
    run: RunPaths, config: TrainConfig, resume: bool, force: bool = False
) -> RunLock:
    """Lock the run directory (one writer) and write its config; returns the held lock.

    - A directory that holds files but no run is refused (its files are named) unless
      ``force``: nothing of the user's is overwritten without asking. A ``config.json`` that
      is not a run's config (another tool's) is such a file.
    - A run that never started (its config, but no checkpoint and no summary: it failed before
      its first checkpoint) is started afresh.
    - Any other run is continued only with ``resume`` and the same config; a different config
      is an error that names the differing fields.

    Temporary files a killed writer left behind are removed once the lock is held.
    """
    if run.root.is_dir() and not holds_run_config(run) and not force:
        shown = user_files(run.root)
        if shown:
            raise ValueError(
                f"{run.root} is not empty and holds no run ({shown}); "
                "choose another --out, or pass --force to write into it"
            )
    lock = RunLock(run.root).acquire()
    try:
        for stray in run.root.glob(".*.tmp"):
            stray.unlink(missing_ok=True)
        wanted = to_dict(config)
        started = run.checkpoint.is_file() or run.summary.is_file()
        if run.config.is_file() and started:
            if not resume:
                raise ValueError(
                    f"{run.root} already holds a run; pass --resume or use another --out"
                )
            changes = algorithm_class(config.algo).config_changes(read_json(run.config), config)
            if changes:
                raise ValueError(
                    f"{run.root} holds a run with a different config; cannot resume it "
                    f"({'; '.join(changes[:5])}{'; …' if len(changes) > 5 else ''})"
                )
        write_json(run.config, wanted)
    except BaseException:
        lock.release()
        raise
    return lock


RUN_CONFIG_KEYS = frozenset({"system", "algo", "preset", "seed", "total_steps"})
"""Top-level keys every saved :class:`TrainConfig` has, whatever version wrote it."""


def holds_run_config(run: RunPaths) -> bool:
    """Whether ``config.json`` is a run's: a config with a :class:`TrainConfig`'s keys, or any
    config beside a checkpoint or summary (a damaged run config, which resuming names). Another
    tool's ``config.json``, or text that is not JSON, alone, is the user's file."""
    if not run.config.is_file():
        return False
    if run.checkpoint.is_file() or run.summary.is_file():
        return True
    try:
        data = read_json(run.config)
    except ValueError:
        return False
    return isinstance(data, dict) and RUN_CONFIG_KEYS <= data.keys()


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A run checkpoint, loaded with ``weights_only=True``; clear errors for foreign files."""
    return load_payload(path, CHECKPOINT_KIND, "run")


def final_evaluation(run: RunPaths, config: TrainConfig, algorithm: type[Algorithm]):
    """Score the run's controller on the test bank and write ``test/`` (tables and plot)."""
    system = make_system(config.system)
    controller = algorithm.load_controller(run, config)
    return {
        **config.identity(),
        **score(
            system,
            controller,
            make_bank(system, "test"),
            out=run.evaluation("test"),
            title=f"{config.system}: {config.algo}, seed {config.seed}",
        ),
    }


def fit_model(config: TrainConfig, progress: bool) -> tuple[FitResult, LearnedSystem, int, float]:
    """Fit the learned model from simulator data: (fit, model, simulated steps, seconds)."""
    dyn = config.cac.dynamics
    system = make_system(config.system)
    sim = StepOnlySimulator(system, dyn.num_envs)
    start = time.perf_counter()
    with num_threads(config.threads):
        result = fit_dynamics(dyn, sim, progress=progress)
    learned = LearnedSystem(system.spec, result.model.eval())
    return result, learned, sim.steps_taken, time.perf_counter() - start


def check_budget(config: TrainConfig, fits_dynamics: bool, rollouts: bool = True) -> None:
    """Refuse, before anything is written, a budget that cannot hold the dynamics data (where
    the method fits a model) and, for a method trained on rollouts, one update."""
    dyn = config.cac.dynamics
    data = dyn.train_transitions + dyn.heldout_transitions if fits_dynamics else 0
    if rollouts and config.total_steps < data + config.steps_per_update:
        raise ValueError(
            f"total_steps {config.total_steps} leaves no PPO update: the dynamics data takes at "
            f"least {data} steps and one update {config.steps_per_update}"
        )
    if config.total_steps < data:
        raise ValueError(
            f"total_steps {config.total_steps} cannot hold the dynamics data: at least {data} "
            "steps (cac.dynamics.train_transitions + heldout_transitions)"
        )


@dataclass
class RunState:
    """The mutable progress of a run, saved in every checkpoint."""

    iteration: int = 0
    env_steps: int = 0
    wall_seconds: float = 0.0
    best_mauc: float = float("inf")
    best_iteration: int = -1
    rows: list[dict[str, float]] = field(default_factory=list)
    best_certified: bool = False
    """Whether the best checkpoint met the algorithm's certificate requirement."""


class Trainer:
    """One run of a rollout algorithm in ``out``; :meth:`train` runs it to the budget and
    evaluates the best policy on the test bank. ``on_progress``, if given, is called with the
    env-steps done so far after every update (a sweep's progress bar); it changes nothing of
    the run."""

    def __init__(
        self,
        config: TrainConfig,
        out: str | Path,
        resume: bool = False,
        progress: bool = True,
        log: Log = print,
        force: bool = False,
        on_progress: Progress | None = None,
    ) -> None:
        cls = algorithm_class(config.algo)
        if not issubclass(cls, RolloutAlgorithm):
            raise ValueError(f"{config.algo} is not trained on rollouts; use cac.algos.train")
        check_budget(config, cls.fits_model(config))
        self.config, self.run, self.progress, self.log = config, RunPaths.of(out), progress, log
        self.on_progress = on_progress
        seeds = streams(config.seed)
        self.system = make_system(config.system)
        self.state = RunState()
        self.generators = {
            name: torch.Generator().manual_seed(seeds[name]) for name in ("actions", "ppo", "cmg")
        }
        torch.manual_seed(seeds["networks"])
        self.algorithm = cls(config, self.system, self.generators)
        # The simulator computes PPO's reward; the algorithm labels the rollout with its own.
        self.env = TrackingEnv(self.system, config.ppo.num_envs)
        self.validation = make_bank(self.system, "validation")
        # Everything above validates the config; nothing is written before it succeeds.
        self._lock = prepare_run_dir(self.run, config, resume, force)
        try:
            self._start(cls, resume, seeds)
        except BaseException:
            self._lock.release()
            raise
        self._tensorboard = self._open_tensorboard()
        self._metrics = CsvLog(self.run.metrics)
        self.seeds_together = 1
        """How many seeds this one trained with (its wall-clock figures are the group's)."""

    def _start(self, cls: type[RolloutAlgorithm], resume: bool, seeds: dict[str, int]) -> None:
        if resume and self.run.checkpoint.is_file():
            self._load_checkpoint(self.run.checkpoint)
            self.log(
                f"resumed {self.run.root} at update {self.state.iteration} "
                f"({self.state.env_steps} env-steps)"
            )
        else:
            if cls.fits_model(self.config):
                self._pretrain_dynamics()
            elif cls.uses_true_model(self.config):
                self.algorithm.attach_model(self.system)
            self.env.reset(seeds["env"])

    def close(self) -> None:
        """Release the run directory (the lock); :meth:`train` does it when it returns."""
        if self._tensorboard is not None:
            self._tensorboard.close()
            self._tensorboard = None
        self._lock.release()

    @property
    def out(self) -> Path:
        return self.run.root

    def _pretrain_dynamics(self) -> None:
        result, learned, steps, seconds = fit_model(self.config, self.progress)
        # Wall-clock figures of a run are end to end: the model fit is part of its cost.
        self.state.wall_seconds += seconds
        save_dynamics(self.run.dynamics, self.config.cac.dynamics, result)
        self.algorithm.attach_model(learned)
        self.state.env_steps += steps
        self.log(
            f"dynamics: held-out MSE {result.metrics['heldout_mse']:.3g} "
            f"({steps} simulated steps, counted in the budget)"
        )

    def _validate(self) -> tuple[float, dict[str, float]]:
        """Validation-bank MAUC of the policy and the algorithm's figures of that validation."""
        policy = self.algorithm.policy
        result = evaluate(self.system, PolicyController(policy), self.validation)
        figures = self.algorithm.validation_figures(result, self.validation)
        policy.train()
        return result.mauc_mean, figures

    def train(self, max_updates: int | None = None) -> dict[str, Any]:
        """Train to the budget (or ``max_updates`` more updates, to simulate an interruption)."""
        return train_together([self], max_updates, progress=self.progress)[0]

    @property
    def finished(self) -> bool:
        """Whether the budget holds no further update."""
        return self.state.env_steps + self.config.steps_per_update > self.config.total_steps

    def absorb(self, rollout: Rollout) -> tuple[Rollout, dict[str, float]]:
        """Count a fresh rollout of this seed, label it and let the algorithm prepare it."""
        s = self.state
        s.env_steps += rollout.steps
        row: dict[str, float] = {"iteration": s.iteration + 1, "env_steps": s.env_steps}
        rollout, prepared = self.algorithm.prepare(self.algorithm.label(rollout), s.iteration)
        row.update(prepared)
        row["reward_mean"] = float(rollout.rewards.mean())
        row["terminated_fraction"] = float(rollout.terminated.float().mean())
        return rollout, row

    def conclude(self, row: dict[str, float], seconds: float) -> None:
        """After the update: its validation, metrics row and checkpoint."""
        c, s = self.config, self.state
        s.iteration += 1
        s.wall_seconds += seconds
        row["wall_seconds"] = s.wall_seconds
        row["seeds_together"] = self.seeds_together
        if s.iteration % c.eval_every == 0 or self.finished:
            mauc, figures = self._validate()
            row["validation_mauc"] = mauc
            row.update(figures)
            certified = self.algorithm.certified(figures)
            # A NaN score compares false both ways: once kept it could never be replaced.
            if math.isfinite(mauc) and (certified, -mauc) > (s.best_certified, -s.best_mauc):
                s.best_mauc, s.best_iteration = mauc, s.iteration
                s.best_certified = certified
                extra = {"iteration": s.iteration, "validation_mauc": mauc, **figures}
                self.algorithm.save_best(self.run, extra)
        s.rows.append(row)
        self._write_metrics()
        if s.iteration % c.checkpoint_every == 0 or self.finished:
            self._save_checkpoint()
        if self.on_progress is not None:
            self.on_progress(s.env_steps)

    def check_trained(self) -> None:
        """Refuse a run that ended without an update (so without a policy to evaluate)."""
        s = self.state
        if s.iteration == 0 or s.best_iteration < 0:
            raise ValueError(
                f"total_steps {self.config.total_steps} leaves no PPO update (one needs "
                f"{self.config.steps_per_update} steps after {s.env_steps} already spent)"
            )

    def _write_metrics(self) -> None:
        self._metrics.write(self.state.rows)
        if self._tensorboard is not None:
            row = self.state.rows[-1]
            for name, value in row.items():
                if name not in ("iteration", "env_steps"):
                    self._tensorboard.add_scalar(name, value, row["env_steps"])
            self._tensorboard.flush()

    def _open_tensorboard(self) -> Any:
        """A TensorBoard writer when the ``tensorboard`` package is installed, else None."""
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            return None
        # purge_step drops the events a killed run wrote after its last checkpoint; those at
        # the checkpoint's own step are the checkpoint's rows, which a resumed run never logs
        # again, so they stay.
        return SummaryWriter(str(self.run.tensorboard), purge_step=self.state.env_steps + 1)

    def _save_checkpoint(self) -> None:
        s = self.state
        parts = self.algorithm.state_dict()
        clash = sorted(set(parts) & set(LOOP_KEYS))
        if clash:
            raise RuntimeError(f"{type(self.algorithm).__name__} checkpoints the loop's {clash}")
        payload = {
            "config": to_dict(self.config),
            "run": {
                "iteration": s.iteration,
                "env_steps": s.env_steps,
                "wall_seconds": s.wall_seconds,
                "best_mauc": s.best_mauc,
                "best_iteration": s.best_iteration,
                "rows": s.rows,
                "best_certified": s.best_certified,
            },
            "env": self.env.state_dict(),
            "generators": {k: g.get_state() for k, g in self.generators.items()},
            **parts,
        }
        save_payload(self.run.checkpoint, CHECKPOINT_KIND, payload)

    def _load_checkpoint(self, path: Path) -> None:
        payload = load_checkpoint(path)
        if algorithm_class(self.config.algo).config_changes(payload["config"], self.config):
            raise ValueError(f"{path} was written by a run with a different config")
        run = payload["run"]
        self.state = RunState(
            run["iteration"],
            run["env_steps"],
            run["wall_seconds"],
            run["best_mauc"],
            run["best_iteration"],
            list(run["rows"]),
            # Checkpoints written before certificate-aware selection chose on MAUC alone.
            bool(run.get("best_certified", True)),
        )
        try:
            self.algorithm.load_state_dict(payload)
            self.env.load_state_dict(payload["env"])
            for name, g in self.generators.items():
                g.set_state(payload["generators"][name])
        except (KeyError, RuntimeError, ValueError) as e:
            raise ValueError(f"{path} does not match this run ({e})") from None
        if self.algorithm.fits_model(self.config):
            self.algorithm.attach_model(load_dynamics(self.run.dynamics))
        elif self.algorithm.uses_true_model(self.config):
            self.algorithm.attach_model(self.system)

    def finish(self) -> dict[str, Any]:
        """Evaluate the best policy on the test bank; write test/ and summary.json."""
        summary = final_evaluation(self.run, self.config, type(self.algorithm))
        summary.update(
            env_steps=self.state.env_steps,
            updates=self.state.iteration,
            wall_seconds=self.state.wall_seconds,
            env_steps_per_s=self.state.env_steps / max(self.state.wall_seconds, 1e-9),
            seeds_together=self.seeds_together,
            best_iteration=self.state.best_iteration,
            validation_mauc=self.state.best_mauc,
            best_certified=self.state.best_certified,
            cpu=cpu_description(),
            **self.algorithm.summary(),
        )
        write_json(self.run.summary, summary)
        return summary


class SeedGroup:
    """Trainers of one config up to the seed, at the same update, advanced together: one
    collection over all their environments (:class:`~cac.sim.seeds.SeedEnvs`) and one
    :meth:`~cac.algos.base.RolloutAlgorithm.update_all` per step. Every seed keeps its own
    generators, validation, checkpoints and run directory."""

    def __init__(self, trainers: Sequence[Trainer]) -> None:
        first = trainers[0]
        shape = replace(first.config, {"seed": 0})
        for t in trainers[1:]:
            other = replace(t.config, {"seed": 0})
            if other != shape:
                changes = config_diff(to_dict(shape), to_dict(other))
                raise ValueError(
                    f"seeds trained together need one config up to the seed ({changes[0]})"
                )
        self.trainers = list(trainers)
        self.cls = type(first.algorithm)
        self.env = SeedEnvs([t.env for t in self.trainers])
        c, system = first.config.ppo, first.system
        S = len(self.trainers)
        self.buffer = RolloutBuffer(c.rollout_steps, S * c.num_envs, system.n, system.m)

    def step(self) -> None:
        """One update of every seed, its validation, metrics row and checkpoint."""
        start = time.perf_counter()
        trainers, algorithms = self.trainers, [t.algorithm for t in self.trainers]
        try:
            rollout = collect(
                self.env,
                [a.policy for a in algorithms],
                self.buffer,
                [t.generators["actions"] for t in trainers],
                self.cls.learner_stack(algorithms),
            )
        except NonFiniteAction:
            bad = [t for t in trainers if not _finite(t.algorithm.policy)]
            seeds = [t.config.seed for t in (bad or trainers)]
            which = ""
            if len(trainers) > 1:
                named = ", ".join(map(str, seeds))
                which = f" (seed {named})" if bad else f" (one of seeds {named})"
            raise SeedsDiverged(
                f"training diverged: after {trainers[0].state.iteration} updates the policy's "
                f"actions are no longer finite{which}; "
                f"{(bad or trainers)[0].algorithm.divergence_hint()}",
                seeds if bad else [],
            ) from None
        self.env.scatter()
        absorbed = [
            t.absorb(r) for t, r in zip(trainers, split(rollout, len(trainers)), strict=True)
        ]
        stats = self.cls.update_all(algorithms, [r for r, _ in absorbed])
        # Wall-clock figures of a seed are those of its group: what one waited for it.
        updated = time.perf_counter()
        for t, (_, row), figures in zip(trainers, absorbed, stats, strict=True):
            row.update(figures)
            t.conclude(row, updated - start)
        # The validations, metrics rows and checkpoints too (the next row counts them).
        concluded = time.perf_counter() - updated
        for t in trainers:
            t.state.wall_seconds += concluded


class SeedsDiverged(RuntimeError):
    """Training diverged; ``seeds`` names the seeds whose policy is no longer finite (empty
    when the culprit is unknown)."""

    def __init__(self, message: str, seeds: list[int]) -> None:
        super().__init__(message)
        self.seeds = seeds


def _finite(policy: Any) -> bool:
    return all(bool(torch.isfinite(p).all()) for p in policy.parameters())


def train_together(
    trainers: Sequence[Trainer], max_updates: int | None = None, progress: bool = True
) -> list[dict[str, Any]]:
    """Train seeds of one config to their budget together (or ``max_updates`` more group
    steps, to simulate an interruption), then evaluate each on the test bank; releases every
    run directory when it returns. Seeds resumed at different updates (a run killed between
    two seeds' checkpoints) are brought level first, the ones behind stepping on their own."""
    try:
        for t in trainers:
            if not t._lock.held:
                raise RuntimeError(f"this trainer has released {t.out}; build a new one to resume")
            t.seeds_together = len(trainers)
        first = trainers[0].config
        seeds = ", ".join(str(t.config.seed) for t in trainers)
        bar = tqdm(
            total=sum(t.config.total_steps for t in trainers),
            initial=sum(t.state.env_steps for t in trainers),
            unit="step",
            unit_scale=True,
            desc=f"{first.algo} {first.system} seed{'s' if len(trainers) > 1 else ''} {seeds}",
            disable=not progress,
        )
        group: SeedGroup | None = None
        done_now = 0
        try:
            with num_threads(first.threads):
                while pending := [t for t in trainers if not t.finished]:
                    if max_updates is not None and done_now >= max_updates:
                        return [
                            {"interrupted": True, "iteration": t.state.iteration} for t in trainers
                        ]
                    low = min(t.state.iteration for t in pending)
                    members = [t for t in pending if t.state.iteration == low]
                    if group is None or group.trainers != members:
                        group = SeedGroup(members)
                    before = sum(t.state.env_steps for t in members)
                    group.step()
                    done_now += 1
                    bar.update(sum(t.state.env_steps for t in members) - before)
                    bar.set_postfix(_postfix(trainers))
        finally:
            # Closed before any error is printed, so that the message is not drawn over it.
            bar.close()
        for t in trainers:
            t.check_trained()
        return [t.finish() for t in trainers]
    finally:
        for t in trainers:
            t.close()


def _postfix(trainers: Sequence[Trainer]) -> dict[str, str]:
    states = [t.state for t in trainers]
    wall = max(s.wall_seconds for s in states)
    post = {"steps/s": f"{sum(s.env_steps for s in states) / max(wall, 1e-9):.3g}"}
    # The latest validation of each seed, found from the end: a scan of every row per update
    # would grow with the run (10 seeds × 14 000 rows at the paper preset).
    latest = [
        next((r["validation_mauc"] for r in reversed(s.rows) if "validation_mauc" in r), None)
        for s in states
    ]
    found = [v for v in latest if v is not None]
    if len(found) == len(states):
        post["val MAUC"] = f"{np.mean(found):.3f}"
        post["best"] = f"{np.mean([s.best_mauc for s in states]):.3f}"
    return post


def fit_run(
    config: TrainConfig,
    out: str | Path,
    resume: bool = False,
    progress: bool = True,
    log: Log = print,
    force: bool = False,
) -> dict[str, Any]:
    """A run of a :class:`~cac.algos.base.FittedAlgorithm` (LQR, SD-LQR).

    Writes config.json, dynamics/ where the algorithm fits a model (its data counted in
    ``env_steps``), what the algorithm fits, test/ and summary.json, so that ``cac eval``
    treats the directory like any other run. Resuming refits (the fit is deterministic).
    """
    cls = algorithm_class(config.algo)
    if not issubclass(cls, FittedAlgorithm):
        raise ValueError(f"{config.algo} is trained on rollouts; use cac.algos.train")
    check_budget(config, cls.fits_model(config), rollouts=False)
    run = RunPaths.of(out)
    system = make_system(config.system)
    algorithm = cls(config, system, {})
    lock = prepare_run_dir(run, config, resume, force)
    try:
        start = time.perf_counter()
        fit, steps = None, 0
        with num_threads(config.threads):
            if cls.fits_model(config):
                fit, learned, steps, _ = fit_model(config, progress)
                save_dynamics(run.dynamics, config.cac.dynamics, fit)
                log(f"dynamics: held-out MSE {fit.metrics['heldout_mse']:.3g}")
                algorithm.attach_model(learned)
            elif cls.uses_true_model(config):
                algorithm.attach_model(system)
            algorithm.fit(run, fit, log)
        wall = time.perf_counter() - start
        summary = final_evaluation(run, config, cls)
        summary.update(env_steps=steps, wall_seconds=wall, env_steps_per_s=None)
        write_json(run.summary, summary)
    finally:
        lock.release()
    return summary


def train(
    config: TrainConfig,
    out: str | Path,
    resume: bool = False,
    progress: bool = True,
    log: Log = print,
    force: bool = False,
    on_progress: Progress | None = None,
) -> dict[str, Any]:
    """Run ``config`` (any registered algorithm) in ``out``; returns the final summary.

    ``force`` writes into a directory that holds files but no run (see :func:`prepare_run_dir`).
    ``on_progress`` is called with the env-steps done after every update of a rollout
    algorithm; a fitted one (LQR, SD-LQR) has no updates and reports only by returning.
    """
    if issubclass(algorithm_class(config.algo), RolloutAlgorithm):
        trainer = Trainer(
            config,
            out,
            resume=resume,
            progress=progress,
            log=log,
            force=force,
            on_progress=on_progress,
        )
        return trainer.train()
    return fit_run(config, out, resume=resume, progress=progress, log=log, force=force)


def train_seeds(
    configs: Sequence[TrainConfig],
    outs: Sequence[str | Path],
    resume: bool = False,
    progress: bool = True,
    log: Log = print,
    force: bool = False,
    on_progress: Sequence[Progress] | None = None,
) -> list[dict[str, Any]]:
    """Train configs that differ only in their seed, each into its own run directory, in one
    process: a rollout algorithm's seeds step and update as one batch (:class:`SeedGroup`),
    a fitted one's run one after the other. Returns the summaries in the order given."""
    if len(configs) != len(outs) or not configs:
        raise ValueError("train_seeds needs one output directory per config, and a config")
    if len({str(Path(o).resolve()) for o in outs}) != len(outs):
        raise ValueError("every seed needs its own output directory")
    hooks = list(on_progress) if on_progress is not None else [None] * len(configs)
    if not issubclass(algorithm_class(configs[0].algo), RolloutAlgorithm):
        return [
            fit_run(c, o, resume=resume, progress=progress, log=log, force=force)
            for c, o in zip(configs, outs, strict=True)
        ]
    trainers: list[Trainer] = []
    try:
        for c, o, hook in zip(configs, outs, hooks, strict=True):
            trainers.append(
                Trainer(
                    c, o, resume=resume, progress=progress, log=log, force=force, on_progress=hook
                )
            )
    except BaseException:
        for t in trainers:
            t.close()
        raise
    return train_together(trainers, progress=progress)
