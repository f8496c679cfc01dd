"""The controller interface of the evaluation harness, the controllers that need no training,
and outside controllers named ``module:factory``.

Every controller, learned or not, returns δu and is applied as u = clip_U(u* + δu): the
feedforward u* is added once, by the simulator (SPEC §1).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor

from cac.imports import load_object
from cac.sim.tracking import Observation
from cac.systems.base import ControlAffineSystem


@runtime_checkable
class Controller(Protocol):
    """Maps a batched observation to the feedback correction δu: (N, m)."""

    def __call__(self, obs: Observation) -> Tensor: ...


ControllerFactory = Callable[[ControlAffineSystem], Controller]
"""Builds a controller for a system: what ``--controller module:factory`` names."""


class OpenLoop:
    """δu = 0: the reference control alone."""

    def __init__(self, m: int) -> None:
        self.m = m

    def __call__(self, obs: Observation) -> Tensor:
        return torch.zeros(obs.x.shape[0], self.m, dtype=obs.x.dtype)


_BUILTIN: dict[str, ControllerFactory] = {
    "open-loop": lambda system: OpenLoop(system.m),
}


def builtin_controllers() -> list[str]:
    """The names :func:`make_controller` knows without a ``module:factory``."""
    return list(_BUILTIN)


def make_controller(name: str, system: ControlAffineSystem) -> Controller:
    """The built-in controller ``name`` for ``system``, or the outside one ``module:factory``.

    An outside factory is called with ``system`` and returns a :class:`Controller`; its first
    output is checked (a finite float tensor δu: (N, m) in the dtype of the observation), so a
    wrong controller fails with an error naming it, not deep inside the simulator.
    """
    if ":" in name:
        factory = load_factory(name)
        controller = factory(system)
        if not callable(controller):
            raise ValueError(
                f"controller factory {name!r} returned {type(controller).__name__}, not a "
                "controller (a callable from an Observation to δu: (N, m))"
            )
        return CheckedController(controller, name, system.m)
    if name not in _BUILTIN:
        raise ValueError(
            f"unknown controller {name!r}; choose one of: {', '.join(_BUILTIN)}, "
            "or name your own as module:factory"
        )
    return _BUILTIN[name](system)


def load_factory(spec: str) -> ControllerFactory:
    """The function ``spec`` = ``"module:attr"`` names (``attr`` may be dotted: ``Cls.make``).

    The module is imported from ``sys.path`` and, failing that, from the current directory, as
    ``python -m`` would: the ``cac`` console script does not put the current directory on the
    path, and a user's ``my_controller.py`` usually sits there.
    """
    factory = load_object(spec, "controller", "an outside controller as module:factory")
    attr = spec.partition(":")[2]
    if not callable(factory):
        raise ValueError(
            f"controller {spec!r}: {attr} is of type {type(factory).__name__}, not a factory "
            "(a function that takes the system and returns a controller)"
        )
    try:
        inspect.signature(factory).bind(object())
    except TypeError:
        raise ValueError(
            f"controller {spec!r}: the factory must take one argument, the system"
        ) from None
    except ValueError:
        pass  # no signature to inspect (a builtin): calling it will tell
    return factory


class CheckedController:
    """An outside controller whose first output is checked against the system and the batch.

    Later calls pass through unchanged (the simulator still refuses a non-finite δu); other
    attributes, such as ``diagnostics``, are those of the wrapped controller.
    """

    def __init__(self, controller: Controller, name: str, m: int) -> None:
        self.controller, self.name, self.m = controller, name, m
        self._checked = False

    def __call__(self, obs: Observation) -> Tensor:
        delta_u = self.controller(obs)
        if not self._checked:
            self._check(delta_u, obs)
            self._checked = True
        return delta_u

    def _check(self, delta_u: Any, obs: Observation) -> None:
        what = f"controller {self.name!r}"
        if not isinstance(delta_u, Tensor):
            raise ValueError(
                f"{what} returned {type(delta_u).__name__}, not a Tensor; return δu as a Tensor "
                f"(N, {self.m}), e.g. torch.as_tensor(action, dtype=obs.x.dtype)"
            )
        expected = (obs.x.shape[0], self.m)
        if tuple(delta_u.shape) != expected:
            raise ValueError(
                f"{what} returned δu of shape {tuple(delta_u.shape)}; expected {expected} "
                "(one row per observation, one column per control)"
            )
        if delta_u.dtype != obs.x.dtype:
            raise ValueError(
                f"{what} returned δu of dtype {delta_u.dtype}; expected {obs.x.dtype}, the "
                "dtype of the observation"
            )
        if not bool(torch.isfinite(delta_u).all()):
            bad = (~torch.isfinite(delta_u).all(dim=-1)).nonzero().flatten()[:8].tolist()
            raise ValueError(f"{what} returned a non-finite δu in row(s) {bad} of its first batch")

    def __getattr__(self, attr: str) -> Any:
        # Called only for what the wrapper lacks; the guard keeps copy and pickle, which look
        # attributes up before __init__ ran, from recursing.
        if attr == "controller":
            raise AttributeError(attr)
        return getattr(self.controller, attr)
