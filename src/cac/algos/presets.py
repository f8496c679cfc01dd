"""Named presets per (algorithm, system): ``smoke``, ``quick`` and ``paper`` (SPEC §8).

PPO and CAC get the same budget of simulated env-steps in the same preset; CAC spends part of
it on the transitions its dynamics model is fitted to.

- ``smoke``: seconds; used by the tests and CI: 3 000 steps of 16 environments × 16 steps per
  update, a tiny dynamics model. Numbers mean nothing.
- ``quick``: a few minutes per run on a 2-core machine: 64 environments × 256 steps per update
  (one update sees 16 384 transitions, minibatches of 1024), the paper's other PPO numbers;
  2M steps (Car, TurtleBot), 3M (PVTOL, NeuralLander, Quadrotor). The batch shape was chosen
  on the validation bank (``benchmarks/results/geometry_tuning.md``): the first round's
  256 × 64 with minibatches of 4096 took ~40 small steps per update and stopped improving
  late (validation MAUC 1.33 and 2.90 against 1.20 and 2.07, Car and TurtleBot, PPO). Its
  actor learning rate, 2e-3 (the paper's 3e-4 takes too small steps at this shape: mean KL
  0.004 against the 0.03 target), is the best of three on PPO (``lr_tuning.md``: 1.13 and 1.80
  against 1.20 and 2.07); CAC and the fixed metric share PPO's update.
- ``paper``: the paper's Table 2 with its update batch of 4 environments × 256 steps
  (minibatches of 256) and the budgets of the authors' code (SPEC §11): 15M steps (Car, PVTOL;
  TurtleBot, for which no budget is published), 31M (NeuralLander), 93M (Quadrotor). One CMG
  step per phase: its 1 024 states are the whole rollout.
- In ``quick`` and ``paper``, CAC and the fixed metric reward the unsquared Riemannian distance,
  r = 1/(1 + √(δxᵀMδx)): the best of three reward configurations for both methods on both tuned
  systems (``contraction_tuning.md``: Car, TurtleBot, validation bank, 3 seeds). The other
  systems were not tuned; they take it too.
- In ``quick``, CAC's certificate (``certificate_tuning.md``, validation bank, 3 seeds): the
  Car trains its actor with the certificate penalty at weight 0.1 (validation MAUC 0.978
  against 1.004 without; C_M ≺ 0 on 98% of visited validation states against 84%), on 64
  states a step: 0.978 ± 0.013 and 98%, as with 256 (0.978 ± 0.012, 98%), at half the
  penalty's cost; a tie broken by cost, after the whole table (test columns too) was seen. The
  TurtleBot, whose references move at 0.06–0.16 m/s, asks for the rate λ = 0.1 instead of 0.5.
  At λ = 0.5 no gain can certify with the metric its CMG learns (0% of visited states). Its
  configurations tie on validation MAUC (all within the best's CI), and λ = 0.1 is the one whose
  certificate holds (75% of validation states, against at most 5%). That tie-break was decided
  after the table was seen. PVTOL, the NeuralLander, the Quadrotor and systems of your own were
  not tuned; they take the Car's choice. ``paper`` keeps the paper's actor loss and λ.

A system without budgets of its own (the Segway, the CartPole, a ``module:Class`` of yours) gets
the Car's: 2M steps in ``quick``, 15M in ``paper``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

from cac.algos.config import TrainConfig, replace
from cac.algos.registry import algorithm_class
from cac.sim.tracking import check_seed
from cac.systems import check_system

PRESETS = ("smoke", "quick", "paper")

_QUICK_STEPS = {
    "car": 2_000_000,
    "pvtol": 3_000_000,
    "neurallander": 3_000_000,
    "quadrotor": 3_000_000,
    "turtlebot": 2_000_000,
}
_DEFAULT_BUDGET = "car"
"""Whose budgets a system missing from the tables gets."""
_PAPER_STEPS = {
    "car": 15_000_000,
    "pvtol": 15_000_000,
    "neurallander": 31_000_000,
    "quadrotor": 93_000_000,
    "turtlebot": 15_000_000,
}


def _overrides(name: str, system: str) -> dict[str, Any]:
    if name == "smoke":
        return {
            "total_steps": 3_000,
            "ppo.num_envs": 16,
            "ppo.rollout_steps": 16,
            "ppo.minibatch_size": 128,
            "ppo.epochs": 2,
            "eval_every": 2,
            "checkpoint_every": 1,
            "cac.cmg_batch": 64,
            "cac.cmg_steps": 4,
            "cac.cmg_warmup_steps": 5,
            "cac.dynamics.steps": 5,
            "cac.dynamics.num_envs": 64,
            "cac.dynamics.train_transitions": 500,
            "cac.dynamics.heldout_transitions": 100,
            "cac.dynamics.hidden": [32, 32],
        }
    if name == "quick":
        certificate: dict[str, Any] = (
            {"cac.ccm.lam": 0.1}
            if system == "turtlebot"
            else {"cac.actor_certificate": 0.1, "cac.actor_certificate_states": 64}
        )
        return {
            **certificate,
            "total_steps": _QUICK_STEPS.get(system, _QUICK_STEPS[_DEFAULT_BUDGET]),
            "ppo.num_envs": 64,
            "ppo.rollout_steps": 256,
            "ppo.minibatch_size": 1024,
            "ppo.lr_actor": 2e-3,
            "cac.reward_form": "distance",
            "eval_every": 5,
            "checkpoint_every": 5,
            "cac.dynamics.steps": 1500,
            "cac.dynamics.train_transitions": 100_000,
            "cac.dynamics.heldout_transitions": 10_000,
        }
    return {
        "total_steps": _PAPER_STEPS.get(system, _PAPER_STEPS[_DEFAULT_BUDGET]),
        "ppo.num_envs": 4,
        "ppo.rollout_steps": 256,
        "ppo.minibatch_size": 256,
        "cac.cmg_steps": 1,
        "cac.reward_form": "distance",
        "eval_every": 50,
        "checkpoint_every": 50,
    }


NAMED = ("system", "algo", "preset", "seed")
"""Fields chosen by their own argument, never by a dotted override."""
DERIVED = ("cac.dynamics.system", "cac.dynamics.seed")
"""Fields :class:`~cac.algos.config.TrainConfig` sets to the run's system and seed."""


def preset_config(
    algo: str, system: str, name: str, /, seed: int = 0, **overrides: Any
) -> TrainConfig:
    """The ``name`` preset of ``algo`` on ``system`` with ``seed``, plus dotted ``overrides``."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of: {', '.join(PRESETS)}")
    algorithm_class(algo)
    check_overrides(overrides)
    check_system(system)
    # The learned model is fitted on the run's system, from its seed: those fields follow the
    # run's (a config printed by ``cac config`` gives them back unchanged).
    for key, own in zip(DERIVED, (system, seed), strict=True):
        if key in overrides and overrides[key] != own:
            raise ValueError(
                f"{key} is the run's own {key.rsplit('.', 1)[1]} ({own!r}); it cannot be set "
                f"to {overrides[key]!r}"
            )
    base = TrainConfig(system=system, algo=algo, preset=name, seed=check_seed(seed))
    values = {**_overrides(name, system), **overrides}
    return replace(base, values)


def check_read(
    algos: Sequence[str], systems: Sequence[str], preset: str, overrides: dict[str, Any]
) -> None:
    """Refuse an override that changes a field none of ``algos`` reads (``--algo ppo --set
    cac.ccm.lam=1``): the run's config would record a setting that did nothing. One that gives
    a field its preset's value is a no-op, and passes (a config printed by ``cac config`` and
    fed back through ``--set`` resolves to itself)."""
    classes = [algorithm_class(a) for a in algos]
    for key, value in overrides.items():
        # The derived fields follow the run's own system and seed; preset_config checks them.
        if key in DERIVED or any(cls.reads(key) for cls in classes):
            continue
        for system in systems:
            preset_value = _field(preset_config(algos[0], system, preset), key)
            if _field(preset_config(algos[0], system, preset, **{key: value}), key) != preset_value:
                raise ValueError(
                    f"{' or '.join(algos)} does not read {key}; --set {key}=… would change nothing"
                )


def _field(config: TrainConfig, key: str) -> Any:
    value: Any = config
    for part in key.split("."):
        value = getattr(value, part)
    return value


def check_overrides(overrides: dict[str, Any]) -> None:
    """Refuse a dotted override of a field that has its own argument (``--set seed=3``)."""
    named = [key for key in NAMED if key in overrides]
    if named:
        raise ValueError(f"{named[0]} is chosen with --{named[0]}, not with --set {named[0]}=…")


def parse_overrides(pairs: Sequence[str]) -> dict[str, Any]:
    """Dotted overrides from ``--set KEY=VALUE`` arguments: a VALUE that parses as JSON is that
    value (``3``, ``true``, ``[64, 64]``), any other is the string; checked as
    :func:`check_overrides` does."""
    overrides: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"--set takes key=value, got {pair!r}")
        try:
            overrides[key] = json.loads(raw)
        except json.JSONDecodeError:
            overrides[key] = raw
    check_overrides(overrides)
    return overrides
