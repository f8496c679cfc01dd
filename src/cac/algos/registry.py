"""The algorithms ``cac train`` knows, by name: the one place that maps names to classes.

A new algorithm is one file with a subclass of :class:`~cac.algos.base.RolloutAlgorithm` or
:class:`~cac.algos.base.FittedAlgorithm`, and one :func:`register_algorithm` line; or, for a
class outside the package, the name ``"module:Class"``: :func:`algorithm_class` imports
``module`` (from ``sys.path``, then the current directory) and registers ``Class`` under that
name. A run config keeps it, so ``cac eval`` and ``cac sweep``'s workers import it again.
"""

from __future__ import annotations

from cac.algos.base import Algorithm
from cac.imports import load_object

_ALGORITHMS: dict[str, type[Algorithm]] = {}


def register_algorithm(name: str, cls: type[Algorithm]) -> type[Algorithm]:
    """Make ``cls`` trainable as ``algo = name`` (``cac train --algo name``)."""
    if not (isinstance(cls, type) and issubclass(cls, Algorithm)):
        raise TypeError(f"{cls!r} is not a subclass of cac.algos.base.Algorithm")
    known = _ALGORITHMS.get(name)
    if known is not None and known is not cls:
        raise ValueError(f"algorithm {name!r} is already registered ({known.__name__})")
    _ALGORITHMS[name] = cls
    return cls


def algorithm_names() -> tuple[str, ...]:
    """Every registered algorithm name, built-ins first."""
    return tuple(_ALGORITHMS)


def algorithm_class(name: str) -> type[Algorithm]:
    """The class registered as ``name`` or, for ``"module:Class"``, imported and registered; a
    clear error naming the choices otherwise."""
    if name not in _ALGORITHMS and ":" in name:
        cls = load_object(name, "algorithm", "a class as module:Class, e.g. myalgo:MyAlgorithm")
        if not (isinstance(cls, type) and issubclass(cls, Algorithm)):
            raise ValueError(f"algorithm {name!r} is not a subclass of cac.algos.base.Algorithm")
        register_algorithm(name, cls)
    if name not in _ALGORITHMS:
        raise ValueError(
            f"unknown algo {name!r}; choose one of: {', '.join(_ALGORITHMS)}, or name your own "
            "class as module:Class"
        )
    return _ALGORITHMS[name]


def _register_builtins() -> None:
    from cac.algos.c3m import C3MAlgorithm
    from cac.algos.cac import CACAlgorithm
    from cac.algos.fixed_metric import FixedMetricAlgorithm
    from cac.algos.lqr import LQRAlgorithm, SDLQRAlgorithm
    from cac.algos.ppo import PPOAlgorithm

    register_algorithm("cac", CACAlgorithm)
    register_algorithm("ppo", PPOAlgorithm)
    register_algorithm("c3m", C3MAlgorithm)
    register_algorithm("lqr", LQRAlgorithm)
    register_algorithm("sd-lqr", SDLQRAlgorithm)
    register_algorithm("cac-fixed-metric", FixedMetricAlgorithm)


_register_builtins()
