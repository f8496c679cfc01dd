"""Run directories as a format to read: config, controller, evaluation, finished runs.

Everything that uses a trained run (``cac eval``, robustness, sim-to-real, export, the
report) goes through this module; none of them imports the training loop. The files are
named in :mod:`cac.rundir`.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from cac.algos.config import TrainConfig, from_dict, replace, to_dict
from cac.algos.methods import method_of, method_parts
from cac.algos.presets import PRESETS, preset_config
from cac.algos.registry import algorithm_class
from cac.eval.banks import make_bank
from cac.eval.controllers import Controller
from cac.eval.harness import CURVE_TABLE, TRAJECTORY_TABLE, evaluate, save_figure_tables
from cac.eval.perturb import Perturbation
from cac.eval.scoring import score
from cac.io import write_json
from cac.rundir import RunLock, RunPaths, is_own_file, read_json
from cac.systems import make_system


def load_run_config(run_dir: str | Path) -> TrainConfig:
    """The resolved config a run was trained with (``config.json``), validated."""
    run = RunPaths.of(run_dir)
    if not run.config.is_file():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no config.json)")
    try:
        return from_dict(TrainConfig, read_json(run.config))
    except ValueError as e:
        raise ValueError(f"{run.config}: {e}") from None


def load_controller(run_dir: str | Path, config: TrainConfig | None = None) -> Controller:
    """The controller a run directory holds: its best policy, or LQR on its model, ..."""
    config = config or load_run_config(run_dir)
    return algorithm_class(config.algo).load_controller(RunPaths.of(run_dir), config)


def load_policy_network(run_dir: str | Path, config: TrainConfig | None = None) -> Any:
    """The policy network of a run (for export), or None where its controller has none."""
    config = config or load_run_config(run_dir)
    return algorithm_class(config.algo).load_policy(RunPaths.of(run_dir), config)


def evaluate_run(
    run_dir: str | Path,
    bank: str = "test",
    write: bool = False,
    perturbation: Perturbation | None = None,
) -> dict[str, Any]:
    """MAUC mean and 95% CI of a run's controller on ``bank``, and its inference time.

    With ``perturbation`` the plant (not the reference, not the controller's model) is
    perturbed; see :mod:`cac.eval.perturb`. With ``write`` the tables, the tracking plot and
    this summary (as ``summary.json``) go to ``run_dir/eval-BANK/`` (a perturbed plant:
    ``eval-BANK-perturbed-SPEC/``, see :meth:`cac.rundir.RunPaths.command_evaluation`), which
    the summary names as ``out``; the ``test/`` that training wrote is never touched. Writing
    holds the run's lock, shared with other evaluations: a run that is still training is
    refused, not scored on a policy it is about to replace. ``finished`` says whether the run
    had ended (``summary.json``); a killed run is scored on the best policy it saved.
    """
    run = RunPaths.of(run_dir)
    lock = RunLock(run.root, shared=True).acquire() if write and run.root.is_dir() else None
    try:
        return _evaluate(run_dir, bank, write, perturbation)
    finally:
        if lock is not None:
            lock.release()


def _evaluate(
    run_dir: str | Path, bank: str, write: bool, perturbation: Perturbation | None
) -> dict[str, Any]:
    run = RunPaths.of(run_dir)
    config = load_run_config(run_dir)
    system = make_system(config.system)
    controller = load_controller(run_dir, config)
    spec = perturbation.spec() if perturbation is not None else ""
    out = run.command_evaluation(bank, spec) if write else None
    summary = {
        **config.identity(),
        **score(
            system,
            controller,
            make_bank(system, bank),
            perturbation,
            out=out,
            title=f"{config.system}: {config.algo}, seed {config.seed}"
            + (f" ({spec})" if spec else ""),
        ),
        "run": str(run_dir),
        "finished": run.summary.is_file(),
    }
    if out is not None:
        summary["out"] = str(out)
        write_json(out / "summary.json", summary)
    return summary


def has_figure_tables(run_dir: str | Path) -> bool:
    """Whether the run's ``test/`` holds the tables a report draws its figures from."""
    test = RunPaths.of(run_dir).evaluation("test")
    return (test / CURVE_TABLE).is_file() and (test / TRAJECTORY_TABLE).is_file()


FIGURE_TABLE_RTOL = 1e-6
"""How far a re-evaluated episode's MAUC may lie from the one training recorded: the same
policy on the same bank repeats it to the bit on one machine, and to rounding on another CPU's
vector kernels; anything larger means the run is not the one that was scored."""


def complete_figure_tables(run_dir: str | Path) -> float:
    """Write the figures' tables into the ``test/`` of a run scored before they existed.

    The run's selected controller is evaluated on the test bank again, holding the run's lock,
    and the tables are written only if every episode's MAUC repeats ``test/episodes.csv`` (to
    :data:`FIGURE_TABLE_RTOL`); nothing that training wrote is changed. Returns the largest
    relative difference seen.
    """
    run = RunPaths.of(run_dir)
    recorded_path = run.evaluation("test") / "episodes.csv"
    if not recorded_path.is_file():
        raise FileNotFoundError(f"{run_dir} has no test evaluation ({recorded_path} is missing)")
    lock = RunLock(run_dir).acquire()
    try:
        config = load_run_config(run_dir)
        system = make_system(config.system)
        result = evaluate(system, load_controller(run_dir, config), make_bank(system, "test"))
        recorded = pd.read_csv(recorded_path)["mauc"].to_numpy()
        again = result.episodes["mauc"].to_numpy()
        if recorded.shape != again.shape:
            raise ValueError(
                f"{recorded_path} has {recorded.size} episodes, today's test bank {again.size}: "
                "the run was scored on another bank"
            )
        gap = float(np.max(np.abs(again - recorded) / np.maximum(np.abs(recorded), 1e-12)))
        if not gap <= FIGURE_TABLE_RTOL:  # a NaN fails too
            raise ValueError(
                f"{run_dir}: the re-evaluated test MAUC differs from {recorded_path} by up to "
                f"{gap:.2e} (relative): not the controller that was scored, or scored on another "
                "kind of CPU (summary.json's cpu); figure tables not written"
            )
        save_figure_tables(run.evaluation("test"), result)
    finally:
        lock.release()
    return gap


UNSCORED = ("total_steps", "threads", "checkpoint_every")
"""Fields that do not make a run another variant of its method: the budget is a column of its
own, and the thread count and checkpoint spacing leave the numbers as they are."""


def _leaves(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested config dict as {dotted path: value}."""
    flat: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            flat.update(_leaves(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def variant_of(config: TrainConfig) -> str:
    """Where a run departs from its method at its preset: the fields the method reads that
    differ, as ``key=value`` in the form ``--set`` takes (``"ppo.gae_lambda=0.9"``); ``""``
    for a run of the preset itself. A preset changed since the run was trained shows here
    too: the run is then not today's preset."""
    algo, overrides = method_parts(method_of(config))
    if config.preset in PRESETS:
        base = preset_config(algo, config.system, config.preset, config.seed, **overrides)
    else:
        built = TrainConfig(system=config.system, algo=algo, preset=config.preset, seed=config.seed)
        base = replace(built, overrides)
    used = algorithm_class(config.algo).used_config
    run, preset = _leaves(used(to_dict(config))), _leaves(used(to_dict(base)))
    changed = sorted(
        k for k in set(run) | set(preset) if k not in UNSCORED and run.get(k) != preset.get(k)
    )
    return ", ".join(f"{k}={json.dumps(run.get(k))}" for k in changed)


def run_label(config: TrainConfig) -> str:
    """The method of a run as tables name it: ``ppo``, or ``ppo [ppo.gae_lambda=0.9]`` for a
    variant (:func:`variant_of`), which is another row, never pooled with the preset's runs."""
    variant = variant_of(config)
    return method_of(config) + (f" [{variant}]" if variant else "")


RunIdentity = tuple[str, str, int, str, int]
"""(system, method label, seed, preset, total_steps): two runs of one identity are one seed
twice."""


def run_identity(config: TrainConfig) -> RunIdentity:
    """The identity of the run trained with ``config``; the method carries its variant."""
    return (config.system, run_label(config), config.seed, config.preset, config.total_steps)


def refuse_duplicates(runs: Iterable[tuple[str | Path, TrainConfig]]) -> None:
    """Raise ``ValueError`` naming both paths when two (path, config) runs share an identity.

    A copied or re-run directory would otherwise enter a mean as a second seed.
    """
    seen: dict[RunIdentity, str | Path] = {}
    for path, config in runs:
        identity = run_identity(config)
        if identity in seen:
            first = seen[identity]
            system, method, seed, preset, steps = identity
            what = f"{method} on {system}, seed {seed}, preset {preset}, {steps:,} steps"
            if Path(first).resolve() == Path(path).resolve():
                raise ValueError(f"{first} and {path} are the same run directory given twice")
            raise ValueError(
                f"{first} and {path} are both {what}: pooling them would count seed {seed} "
                "twice; remove or move one of them"
            )
        seen[identity] = path


@dataclass(frozen=True)
class RunRecord:
    """A finished run: where it is, what it is, and its ``summary.json``."""

    path: Path
    config: TrainConfig
    summary: dict[str, Any]

    @property
    def paths(self) -> RunPaths:
        return RunPaths.of(self.path)

    @property
    def system(self) -> str:
        return self.config.system

    @property
    def method(self) -> str:
        """The method with its variant, if any (:func:`run_label`)."""
        return run_label(self.config)

    @property
    def seed(self) -> int:
        return self.config.seed

    @property
    def preset(self) -> str:
        return self.config.preset

    @property
    def total_steps(self) -> int:
        return self.config.total_steps


SET_ASIDE = re.compile(r"\.replaced-\d+$")
"""The name of a run directory a sweep moved aside (``DIR.replaced-K``)."""


def set_aside_path(path: str | Path) -> Path:
    """Where to move the run directory ``path`` aside: the first free ``DIR.replaced-K``."""
    k = 1
    while Path(f"{path}.replaced-{k}").exists():
        k += 1
    return Path(f"{path}.replaced-{k}")


def find_runs(root: str | Path) -> tuple[list[RunRecord], list[Path]]:
    """Finished runs under ``root`` and the run directories that have not finished.

    Runs a sweep set aside for another config (``DIR.replaced-K``, :func:`check_existing
    <cac.experiments.sweep.check_existing>`) are not the sweep's and are skipped."""
    runs, unfinished = [], []
    root = Path(root)
    for config_path in sorted(root.rglob(RunPaths.of(root).config.name)):
        path = config_path.parent
        inside = path.relative_to(root).parts
        if path.name == "dynamics" or any(
            SET_ASIDE.search(part) or is_own_file(part) for part in inside
        ):
            continue
        run = RunPaths.of(path)
        if not run.summary.is_file():
            unfinished.append(path)
            continue
        runs.append(RunRecord(path, load_run_config(path), read_json(run.summary)))
    return runs, unfinished
