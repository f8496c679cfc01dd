"""Named methods: an algorithm plus config overrides (what sweeps and reports call a method).

``cac-no-entropy`` is the paper's ablation, CAC without the CMG entropy term;
``cac-fixed-metric`` (SPEC §13.2) has CAC's reward with a constant metric and no CMG;
``cac-identity-penalty`` is CAC whose actor's certificate penalty uses M = I instead of the
learned metric (the ablation that removes the metric from the penalty; only for a preset with a
penalty, ``cac.actor_certificate > 0``).
"""

from __future__ import annotations

from typing import Any

from cac.algos.config import TrainConfig, to_dict

METHODS: dict[str, tuple[str, dict[str, Any]]] = {
    "cac": ("cac", {}),
    "cac-no-entropy": ("cac", {"cac.cmg_entropy": False}),
    "cac-fixed-metric": ("cac-fixed-metric", {}),
    "cac-identity-penalty": ("cac", {"cac.actor_certificate_metric": "identity"}),
    "ppo": ("ppo", {}),
    "c3m": ("c3m", {}),
    "lqr": ("lqr", {}),
    "sd-lqr": ("sd-lqr", {}),
}
"""Method → (algorithm, dotted config overrides)."""


def method_parts(method: str) -> tuple[str, dict[str, Any]]:
    """(algorithm, dotted overrides) of ``method``: a named method, else an algorithm of that
    name (a user's ``module:Class``), with no overrides."""
    return METHODS.get(method, (method, {}))


def _lookup(data: dict[str, Any], path: str) -> Any:
    node: Any = data
    for key in path.split("."):
        node = node.get(key) if isinstance(node, dict) else None
    return node


def method_of(config: TrainConfig) -> str:
    """The method a run config belongs to: the most specific one whose overrides it holds.

    A config of an algorithm with no method of its own (one registered by a user) is named
    after its algorithm.
    """
    data = to_dict(config)
    matches = [
        (len(overrides), name)
        for name, (algo, overrides) in METHODS.items()
        if algo == config.algo
        and all(_lookup(data, path) == value for path, value in overrides.items())
    ]
    return max(matches)[1] if matches else config.algo
