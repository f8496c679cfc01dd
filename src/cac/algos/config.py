"""Run configurations of ``cac train``: validated dataclasses that round-trip through JSON."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import itertools
import math
import re
import textwrap
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from cac.algos.fit_dynamics import DynamicsConfig
from cac.certificates.ccm import LOOPS
from cac.certificates.losses import CCMLossConfig
from cac.control.lqr import LQRConfig
from cac.models.mlp import check_widths
from cac.rl.ppo import PPOConfig
from cac.sim.rewards import REWARD_FORMS
from cac.sim.tracking import check_seed
from cac.systems import check_system


@dataclass(frozen=True)
class CACConfig:
    """What CAC adds to PPO (Algorithm 1)."""

    ccm: CCMLossConfig = field(
        default_factory=lambda: CCMLossConfig(pd_form="max", w2_squared=True)
    )
    """The CMG loss of Eq. (9), with its entropy term. CAC's defaults differ from the paper's
    (SPEC §13.1): the largest eigenvalue for L_PD (the paper's random directions under-report
    violations ~20×) and a squared ‖C_W2‖."""
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    """The model pre-training; its simulated steps count toward the run's budget. Its system
    and seed are always those of the run."""
    true_model: bool = False
    """Give the CMG, its certificate and the actor's certificate penalty the true system's f
    and B in place of the model fitted to simulator data (Algorithm 1): an ablation of that
    model's error. No model is fitted, no data steps are spent and the run has no
    ``dynamics/``."""
    cmg_lr: float = 1e-3
    """Adam learning rate of the CMG (the metric generator)."""
    cmg_batch: int = 1024
    """States drawn from the latest rollout for one CMG gradient step."""
    ppo_updates_per_cmg: int = 3
    """Freeze-and-learn n: one CMG phase, then n PPO updates with the CMG frozen."""
    cmg_steps: int = 16
    """CMG gradient steps per CMG phase: 16 × 1 024 states is one pass over a rollout of
    256 × 64 (or 64 × 256) transitions (SPEC §13.1; the first round took 1)."""
    cmg_warmup_steps: int = 500
    """At most this many extra CMG gradient steps in the first phase, on the initial policy's
    rollout, before the first policy update (the warm-up)."""
    cmg_warmup_target: float = 0.0
    """The warm-up stops early once the CCM terms of Eq. (9) (without the entropy) average at
    or below this on its minibatch; 0 means once every condition holds with its margin."""
    cmg_sampling: str = "shuffle"
    """How a CMG step draws its ``cmg_batch`` states from the latest rollout: ``replace``
    (uniformly, with replacement) or ``shuffle`` (consecutive slices of a permutation, so
    N·T / cmg_batch steps see every state once; the frozen closed loop, f̂, B̂, B⊥, their
    Jacobians, u and K, is then computed once per phase for all states and reused)."""
    cmg_entropy: bool = True
    """The reward-conditioned CMG entropy term; False is the paper's ablation."""
    structured_metric: bool = False
    """C3M's structured W (see ``MetricConfig.unactuated``): C_W2 = 0 by construction where B
    is constant and acts on a subset of the coordinates (Car, PVTOL, NeuralLander); under the
    learned model only as nearly as B̂ is (the coordinates are taken from the true system)."""
    metric_scale: float = 5.0
    """s: the metric of ``cac-fixed-metric`` is M = s·I, of trace n·s, the trace the reward's
    metric is normalised to with ``reward_metric = "normalised"`` (s = 5 was good on the Car)."""
    metric_weights: tuple[float, ...] = ()
    """``cac-fixed-metric`` only: the constant metric's diagonal, rescaled to trace n·s (one
    positive weight per state coordinate); empty: s·I. With the mean diagonal of a learned M̄ it
    is the learned metric's average shape held constant (``benchmarks/metric_shape.py``)."""
    reward_metric: str = "normalised"
    """The M of Eq. (10): ``raw`` (the CMG's M = W⁻¹, whose scale Eq. 3–5 leave free, so the
    bounds on W set it) or ``normalised`` (M̄ = M·n·s / tr M, SPEC §13.1)."""
    reward_metric_blend: float = 0.0
    """β: the reward's metric is (1 − β)·M̄ + β·s·I, the normalised learned metric blended with
    the fixed one (both of trace n·s; needs ``reward_metric = "normalised"``). 0 is CAC's
    metric, 1 is ``cac-fixed-metric``'s reward with the CMG still trained. A floor under the
    weight of every coordinate: the TurtleBot's learned metric weighs its heading ~10× less than
    its position (``benchmarks/results/metric_shape_turtlebot.md``)."""
    reward_form: str = "squared"
    """``squared``: r = 1/(1 + δxᵀMδx) (Eq. 10); ``distance``: r = 1/(1 + √(δxᵀMδx))."""
    metric_sample: str = "mean"
    """The metric of the reward: ``mean`` (the CMG's mean; the CMG entropy then reaches the
    policy only through that mean: the CMG loss is taken on sampled W = μ + σ∘ξ, so the wider σ
    the entropy term asks for changes μ's gradient) or ``phase`` (one metric field M ~ M_χ drawn
    after every CMG phase, Eq. 10, which the entropy also reaches directly)."""

    checkpoint_certificate: float = 0.0
    """Certificate-aware checkpoint choice (issue 12): a validated checkpoint counts as
    certified when C_M ≺ 0 (under the learned model, at λ) holds on at least this fraction of
    512 states its policy visited on the validation bank, and a certified checkpoint is kept
    over any uncertified one (then the lower validation MAUC). 0: MAUC alone, the paper's rule."""
    actor_certificate: float = 0.0
    """Weight of a certificate penalty in the actor's loss (issue 12 item 4): at every PPO
    minibatch step, the mean over ``actor_certificate_states`` states of the latest rollout of
    relu(λ_max(C_M) / m̄ + ε), C_M of Eq. (3) under the learned model and the frozen metric with
    the current policy's u and K = ∂u/∂x (m̄ = mean tr M / n, so the penalty is scale-free).
    0: none, the paper's actor loss."""
    actor_certificate_states: int = 256
    """States, drawn anew for every PPO update, the actor's certificate penalty is taken on
    (64 in ``quick``: as good as 256 on the Car's validation bank at half the cost)."""
    actor_certificate_metric: str = "cmg"
    """The metric of the actor's certificate penalty: ``cmg`` (the learned M) or ``identity``
    (M = I, Ṁ = 0: contraction of the closed loop in the Euclidean metric; the ablation that
    removes the learned metric from the penalty)."""
    certificate_loop: str = "smooth"
    """The closed loop whose C_M the CMG loss, the actor's certificate penalty and the
    certificate-aware checkpoint choice take: ``smooth`` (Eq. 3 with the policy's unclipped u
    and K = ∂u/∂x) or ``applied`` (the loop the plant runs: u clipped to U, and no gain on a
    saturated input; :meth:`cac.certificates.ccm.ClosedLoop.applied`), whose certificate the
    ``validation_C_M_fraction`` of ``metrics.csv`` then is. On the NeuralLander an input
    saturates on most visited states, so the smooth certificate there is of gains the plant
    does not apply (``benchmarks/results/applied_certificate.md``). On the applied loop the
    penalty passes no gradient through a saturated input, so it cannot pull the policy out of
    saturation."""

    def __post_init__(self) -> None:
        if not 0 <= self.checkpoint_certificate <= 1:
            raise ValueError(
                f"cac.checkpoint_certificate must lie in [0, 1], got {self.checkpoint_certificate}"
            )
        if not self.cmg_lr > 0:
            raise ValueError(f"cac.cmg_lr must be positive, got {self.cmg_lr}")
        if not self.actor_certificate >= 0:
            raise ValueError(f"cac.actor_certificate must be >= 0, got {self.actor_certificate}")
        for name in ("cmg_batch", "ppo_updates_per_cmg", "cmg_steps", "actor_certificate_states"):
            if getattr(self, name) < 1:
                raise ValueError(f"cac.{name} must be at least 1, got {getattr(self, name)}")
        for name, choices in (
            ("cmg_sampling", ("replace", "shuffle")),
            ("reward_metric", ("raw", "normalised")),
            ("reward_form", REWARD_FORMS),
            ("metric_sample", ("mean", "phase")),
            ("actor_certificate_metric", ("cmg", "identity")),
            ("certificate_loop", LOOPS),
        ):
            if getattr(self, name) not in choices:
                raise ValueError(
                    f"cac.{name} must be one of {', '.join(choices)}, got {getattr(self, name)!r}"
                )
        if self.actor_certificate_metric == "identity" and self.actor_certificate == 0:
            raise ValueError(
                "cac.actor_certificate_metric = 'identity' changes nothing without a penalty: "
                "set cac.actor_certificate > 0 (this system's preset has none)"
            )
        if not self.metric_scale > 0:
            raise ValueError(f"cac.metric_scale must be positive, got {self.metric_scale}")
        if not 0 <= self.reward_metric_blend <= 1:
            raise ValueError(
                f"cac.reward_metric_blend must lie in [0, 1], got {self.reward_metric_blend}"
            )
        if self.reward_metric_blend > 0 and self.reward_metric != "normalised":
            raise ValueError(
                "cac.reward_metric_blend needs cac.reward_metric = 'normalised' (a raw metric's "
                f"scale is not that of s·I), got {self.reward_metric!r}"
            )
        if not all(w > 0 for w in self.metric_weights):
            raise ValueError(f"cac.metric_weights must be positive, got {self.metric_weights}")
        if self.cmg_warmup_steps < 0:
            raise ValueError(f"cac.cmg_warmup_steps must be >= 0, got {self.cmg_warmup_steps}")
        # The CCM terms are non-negative: a target below 0 would never end the warm-up early.
        if not self.cmg_warmup_target >= 0:
            raise ValueError(f"cac.cmg_warmup_target must be >= 0, got {self.cmg_warmup_target:g}")


@dataclass(frozen=True)
class C3MConfig:
    """C3M (SPEC §9): controller and deterministic metric trained on Eq. (9) without entropy,
    on states of the controller's own rollouts (collected with ``ppo.num_envs`` ×
    ``ppo.rollout_steps`` per round, like every algorithm)."""

    ccm: CCMLossConfig = field(default_factory=CCMLossConfig)
    """The loss of Eq. (9); its entropy weight is unused."""
    hidden: tuple[int, ...] = (128, 128)
    """Hidden layers of w₁ and w₂."""
    width: int = 32
    """c: rows of w₁."""
    explore_std: float = 0.1
    """Exploration noise on δu while collecting, as a fraction of U's half-width."""
    lr: float = 1e-3
    """Adam learning rate of the controller and the metric together."""
    batch: int = 1024
    """States drawn from the latest rollout for one gradient step."""
    grad_steps: int = 10
    """Gradient steps on the CCM loss per round of rollouts."""
    structured_metric: bool = False
    """C3M's structured W (as ``cac.structured_metric``)."""

    def __post_init__(self) -> None:
        check_widths("c3m.hidden", self.hidden)
        if not self.lr > 0:
            raise ValueError(f"c3m.lr must be positive, got {self.lr}")
        for name in ("batch", "grad_steps", "width"):
            if getattr(self, name) < 1:
                raise ValueError(f"c3m.{name} must be at least 1, got {getattr(self, name)}")


@dataclass(frozen=True)
class SDLQRConfig:
    """SD-LQR (SPEC §9): the learned factorisation and the Riccati weights."""

    hidden: tuple[int, ...] = (128, 128)
    """Hidden layers of the network giving A_f and B_fⱼ (Tanh)."""
    steps: int = 3000
    """Gradient steps fitting A_f, B_fⱼ to the learned model."""
    batch: int = 1024
    """State pairs (x, x*) per gradient step."""
    lr: float = 1e-3
    """Adam learning rate (cosine-decayed to 0 over ``steps``)."""
    q: float = 1.0
    """State weight: Q = q·I."""
    r: float = 1.0
    """Control weight: R = r·I."""

    def __post_init__(self) -> None:
        check_widths("sd_lqr.hidden", self.hidden)
        if self.steps < 1 or self.batch < 1:
            raise ValueError("sd_lqr.steps and sd_lqr.batch must be at least 1")
        for name in ("lr", "q", "r"):
            if not getattr(self, name) > 0:
                raise ValueError(f"sd_lqr.{name} must be positive, got {getattr(self, name)}")


@dataclass(frozen=True)
class TrainConfig:
    """One training run: algorithm, system, seed, budget and every hyper-parameter."""

    system: str = "car"
    """A registry name, or ``module:Class`` for a system of your own (imported again whenever the
    run is loaded)."""
    algo: str = "cac"
    """A registered algorithm (:mod:`cac.algos.registry`)."""
    preset: str = "custom"
    """The preset the run started from (smoke, quick, paper); ``custom`` when built by hand."""
    seed: int = 0
    """Seeds every random stream of the run (environments, actions, networks, dynamics)."""
    total_steps: int = 2_000_000
    """Budget of simulated env-steps, everything included (rollouts, dynamics data)."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """PPO's update (``ppo``, ``cac``) and the rollout shape N × T of every rollout algorithm."""
    cac: CACConfig = field(default_factory=CACConfig)
    """Used by ``algo = "cac"``; its dynamics section by every model-based algorithm."""
    lqr: LQRConfig = field(default_factory=LQRConfig)
    """Used by ``algo = "lqr"`` only."""
    c3m: C3MConfig = field(default_factory=C3MConfig)
    """Used by ``algo = "c3m"`` only."""
    sd_lqr: SDLQRConfig = field(default_factory=SDLQRConfig)
    """Used by ``algo = "sd-lqr"`` only."""
    eval_every: int = 5
    """PPO updates between validation-bank evaluations (checkpoint selection)."""
    checkpoint_every: int = 5
    """PPO updates between resumable checkpoints."""
    threads: int = 1
    """torch intra-op threads."""

    def __post_init__(self) -> None:
        check_system(self.system)
        # Imported here: the registry imports the algorithms, which import this module.
        from cac.algos.ppo import PPOAlgorithm
        from cac.algos.registry import algorithm_class

        if issubclass(algorithm_class(self.algo), PPOAlgorithm):
            self.ppo.check_minibatches()
        check_seed(self.seed, "seed")
        for name in ("total_steps", "eval_every", "checkpoint_every", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        # The model is always fitted on the run's own system, from the run's seed.
        dynamics = dataclasses.replace(self.cac.dynamics, system=self.system, seed=self.seed)
        object.__setattr__(self, "cac", dataclasses.replace(self.cac, dynamics=dynamics))

    @property
    def steps_per_update(self) -> int:
        return self.ppo.num_envs * self.ppo.rollout_steps

    def identity(self) -> dict[str, Any]:
        """The fields that name a run in every summary."""
        return {"system": self.system, "algo": self.algo, "seed": self.seed, "preset": self.preset}


def to_dict(config: Any) -> dict[str, Any]:
    """A JSON-ready dict of a (nested) config dataclass; tuples become lists."""
    return json_ready(dataclasses.asdict(config))


def json_ready(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    return value


def from_dict(cls: type, data: dict[str, Any], prefix: str = "", default: Any = None) -> Any:
    """Build the dataclass ``cls`` from ``data``; unknown or ill-typed fields are named.

    A field missing from ``data`` takes its value in ``default`` (an instance of ``cls``), else
    its declared default; a nested section's default is its parent field's (so CAC's CMG loss
    keeps CAC's defaults where a partial ``cac.ccm`` is given)."""
    if not isinstance(data, dict):
        raise ValueError(f"{prefix.rstrip('.') or 'config'} must be a mapping")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"unknown config field {prefix}{unknown[0]}")
    values = {}
    for name, raw in data.items():
        hint = hints[name]
        # A nested config class (is_dataclass alone would also accept an instance).
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            factory = fields[name].default_factory
            inner = getattr(default, name) if default is not None else None
            if inner is None and factory is not dataclasses.MISSING:
                inner = factory()
            values[name] = from_dict(hint, raw, f"{prefix}{name}.", inner)
        else:
            values[name] = _coerce(hint, raw, f"{prefix}{name}")
    try:
        if default is not None:
            return dataclasses.replace(default, **values)
        return cls(**values)
    except ValueError as e:
        message = str(e)
        raise ValueError(message if message.startswith(prefix) else prefix + message) from None


def _coerce(hint: Any, raw: Any, name: str) -> Any:
    origin = typing.get_origin(hint)
    if origin is tuple:
        if not isinstance(raw, (list, tuple)):
            raise ValueError(f"config field {name} must be a list")
        item = typing.get_args(hint)[0]  # tuple[X, ...]
        return tuple(_coerce(item, v, f"{name}[{i}]") for i, v in enumerate(raw))
    if origin in (typing.Union, types.UnionType) or origin is typing.Literal:
        return raw
    if hint is bool:
        if not isinstance(raw, bool):
            raise ValueError(f"config field {name} must be true or false, got {raw!r}")
        return raw
    if hint is int:
        # 1e6 and 2.0 are integers written as floats (JSON and --set parse them so).
        if isinstance(raw, float) and raw.is_integer():
            return int(raw)
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise ValueError(f"config field {name} must be an integer, got {raw!r}")
        return raw
    if hint is float:
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise ValueError(f"config field {name} must be a number, got {raw!r}")
        if not math.isfinite(raw):
            raise ValueError(f"config field {name} must be finite, got {raw!r}")
        return float(raw)
    if hint is str and not isinstance(raw, str):
        raise ValueError(f"config field {name} must be a string, got {raw!r}")
    return raw


def config_diff(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted paths of the fields where two config dicts differ, with both values."""
    changes = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            changes += config_diff(a, b, f"{prefix}{key}.")
        elif a != b:
            changes.append(f"{prefix}{key}: {a!r} → {b!r}")
    return changes


def replace(config: Any, overrides: dict[str, Any]) -> Any:
    """``config`` with dotted-path overrides, e.g. ``{"ppo.num_envs": 64}``, validated."""
    data = to_dict(config)
    for path, value in overrides.items():
        node = data
        *parents, leaf = path.split(".")
        for p in parents:
            if not isinstance(node.get(p), dict):
                raise ValueError(f"unknown config field {path}")
            node = node[p]
        if leaf not in node:
            raise ValueError(f"unknown config field {path}")
        node[leaf] = value
    return from_dict(type(config), data)


class ConfigField(typing.NamedTuple):
    """One leaf of a resolved config, as ``cac config`` prints it."""

    key: str
    """Dotted path, the name ``--set`` takes (``ppo.num_envs``)."""
    value: Any
    """JSON-ready value (tuples as lists)."""
    type: str
    """The field's annotation, e.g. ``int`` or ``tuple[int, ...]``."""
    description: str
    """The field's docstring on one line."""


def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each field of the dataclass ``cls``, as one plain line.

    Read from the class source with ``ast``: a string expression right after an annotated
    assignment documents that field (the convention of CleanRL and of this package).
    """
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            source = inspect.getsource(klass)
        except (OSError, TypeError):  # no source to read (a class made at run time)
            continue
        tree = ast.parse(textwrap.dedent(source))
        body = typing.cast(ast.ClassDef, tree.body[0]).body
        for node, following in itertools.pairwise(body):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(following, ast.Expr)
                and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)
            ):
                docs[node.target.id] = _plain(following.value.value)
    return docs


def _plain(doc: str) -> str:
    """A docstring as one line of plain text: reST roles and literals lose their markup."""
    text = re.sub(r":\w+:`~?([^`]*)`", r"\1", " ".join(doc.split()))
    return text.replace("``", "")


def describe_config(config: Any, prefix: str = "") -> list[ConfigField]:
    """Every leaf field of the (nested) config dataclass ``config``, depth first, in order."""
    hints = typing.get_type_hints(type(config))
    docs = field_docs(type(config))
    fields = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            fields += describe_config(value, f"{prefix}{f.name}.")
        else:
            kind = _type_name(hints[f.name])
            fields.append(
                ConfigField(f"{prefix}{f.name}", json_ready(value), kind, docs.get(f.name, ""))
            )
    return fields


def _type_name(hint: Any) -> str:
    """``int``, ``tuple[int, ...]``; a ``Literal`` as its choices, ``random|eigen``."""
    if typing.get_origin(hint) is typing.Literal:
        return "|".join(str(choice) for choice in typing.get_args(hint))
    return hint.__name__ if isinstance(hint, type) else str(hint).replace("typing.", "")
