"""The registry of systems: names, :func:`register_system`, and ``module:Class`` names.

A system is named by its registry name (``"car"``) or, for a class outside the package, by
``"module:Class"``: :func:`make_system` imports ``module`` (from ``sys.path``, then the current
directory), checks and registers ``Class`` under its ``SPEC.name``, and builds it. A run config
keeps the name as it was given, so a run of ``mymodule:MyRobot`` is reloaded in a fresh process
(``cac eval``, ``cac export``) by importing the module again.
"""

from __future__ import annotations

import dataclasses
import re

import torch

from cac.imports import load_object
from cac.systems.base import ControlAffineSystem, SystemSpec

_REGISTRY: dict[str, type[ControlAffineSystem]] = {}
_ALIASES = {"turtlebot3": "turtlebot"}
_NAME = re.compile(r"[a-z][a-z0-9]*")


def _path(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def register_system(cls: type[ControlAffineSystem]) -> type[ControlAffineSystem]:
    """Check ``cls`` and register it under ``cls.SPEC.name``; returns ``cls`` (a decorator too).

    The checks (each failure is a one-line ``ValueError`` naming the class): ``cls`` subclasses
    :class:`ControlAffineSystem`; ``SPEC`` is a :class:`SystemSpec` whose name is lower-case
    letters and digits and not taken by another class; ``Params`` is a dataclass; ``cls()``
    builds; at two states of X, in float32 and float64, ``f`` returns ``(N, n)``, ``B``
    ``(N, n, m)`` and ``B_perp`` ``(N, n, n − m)``, finite, in the dtype of x, and row by row
    (a batch of two gives what each state gives alone). Registering the same ``module:Class``
    again replaces the entry (a reloaded module).
    """
    path = _path(cls) if isinstance(cls, type) else repr(cls)
    if not (isinstance(cls, type) and issubclass(cls, ControlAffineSystem)):
        raise ValueError(f"{path} is not a subclass of cac.systems.ControlAffineSystem")
    spec = getattr(cls, "SPEC", None)
    if not isinstance(spec, SystemSpec):
        raise ValueError(f"{path}: SPEC must be a cac.systems.SystemSpec, got {spec!r}")
    if not _NAME.fullmatch(spec.name):
        raise ValueError(
            f"{path}: SPEC.name {spec.name!r} must be lower-case letters and digits, "
            "starting with a letter (it is the registry name)"
        )
    held = _REGISTRY.get(spec.name)
    if held is not None and _path(held) != _path(cls):
        raise ValueError(f"{path}: the system name {spec.name!r} is taken by {_path(held)}")
    if not (isinstance(cls.Params, type) and dataclasses.is_dataclass(cls.Params)):
        raise ValueError(f"{path}: Params must be a dataclass of physical constants")
    try:
        system = cls()
    except Exception as e:
        raise ValueError(f"{path}() fails: {type(e).__name__}: {e}") from e
    for dtype in (torch.float32, torch.float64):
        _check_functions(system, path, dtype)
    _REGISTRY[spec.name] = cls
    return cls


def _check_functions(system: ControlAffineSystem, path: str, dtype: torch.dtype) -> None:
    """f, B, B⊥ at two states of X (a quarter and three quarters of the box) in ``dtype``."""
    n, m = system.n, system.m
    lo, hi = system.x_min.to(dtype), system.x_max.to(dtype)
    x = lo + (hi - lo) * torch.tensor([[0.25], [0.75]], dtype=dtype)
    for name, shape in (("f", (2, n)), ("B", (2, n, m)), ("B_perp", (2, n, n - m))):
        fn = getattr(system, name)
        try:
            out, alone = fn(x), fn(x[1:])
        except Exception as e:
            raise ValueError(
                f"{path}: {name}(x) fails on a {dtype} batch x: (2, {n}) ({type(e).__name__}: {e})"
            ) from e
        got, got_alone = (
            tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
            for t in (out, alone)
        )
        if got != shape:
            raise ValueError(f"{path}: {name}(x) must return {shape} for x: (2, {n}), got {got}")
        if got_alone != (1, *shape[1:]):
            raise ValueError(
                f"{path}: {name}(x) is not batched: for x: (1, {n}) it gives {got_alone}"
            )
        if out.dtype != dtype:
            raise ValueError(
                f"{path}: {name}(x) must keep the dtype of x ({dtype}), got {out.dtype}"
            )
        if not bool(torch.isfinite(out).all()):
            raise ValueError(f"{path}: {name}(x) is not finite on states of X")
        row = out[1:]
        if name == "B_perp":  # a basis is defined up to a rotation: compare projectors B⊥B⊥ᵀ
            row, alone = row @ row.mT, alone @ alone.mT
        if not torch.allclose(row, alone, rtol=1e-4, atol=1e-5):
            raise ValueError(
                f"{path}: {name}(x) is not batched: its row 1 differs from {name}(x[1:])"
            )


def _import_class(name: str) -> type[ControlAffineSystem]:
    """Import the class of ``"module:Class"`` and register it."""
    obj = load_object(name, "system", "a class as module:Class, e.g. myrobot:MyRobot")
    if not (isinstance(obj, type) and issubclass(obj, ControlAffineSystem)):
        raise ValueError(f"system {name!r} is not a subclass of cac.systems.ControlAffineSystem")
    return register_system(obj)


def system_class(name: str) -> type[ControlAffineSystem]:
    """The class a system name stands for.

    ``name`` is a registry name (any case; ``-`` and ``_`` ignored; ``turtlebot3`` is the
    TurtleBot) or ``"module:Class"``, which is imported and registered.
    """
    if ":" in name:
        return _import_class(name)
    key = name.strip().lower().replace("-", "").replace("_", "")
    key = _ALIASES.get(key, key)
    if key not in _REGISTRY:
        raise ValueError(
            f"unknown system {name!r}; choose one of: {', '.join(_REGISTRY)}, "
            "or name your own class as module:Class"
        )
    return _REGISTRY[key]


def check_system(name: str) -> str:
    """``name`` if it names a system as a run config stores it, else a ``ValueError``.

    A run config holds a registry name exactly (``"car"``, not ``"Car"``: the name identifies
    the run in reports) or ``"module:Class"``, which is imported and checked here.
    """
    if ":" not in name and name not in _REGISTRY:
        raise ValueError(
            f"unknown system {name!r}; choose one of: {', '.join(_REGISTRY)}, "
            "or name your own class as module:Class"
        )
    system_class(name)
    return name


def system_name(name: str) -> str:
    """The registry name (``SPEC.name``) of the system that ``name`` stands for."""
    return system_class(name).SPEC.name


def available_systems() -> list[str]:
    """Registry names: the shipped systems in the paper's order, then those registered since."""
    return list(_REGISTRY)


def make_system(name: str, **params: float) -> ControlAffineSystem:
    """The system called ``name`` with its nominal constants, or with some replaced.

    ``name`` as in :func:`system_class`: ``"car"``, or ``"mymodule:MyRobot"`` for your own.

    >>> make_system("pvtol", mass=0.5).params.mass
    0.5
    """
    system = system_class(name)()
    return system.with_params(**params) if params else system
