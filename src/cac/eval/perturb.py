"""Perturbed evaluation: disturbances, model mismatch, actuator noise and control delay.

A :class:`Perturbation` changes the *plant* the controller is evaluated on, never the reference
(the bank is drawn from the nominal system) nor the controller's own model:

- ``disturbance`` b: ẋ = f + Bu + d(t) with |dᵢ(t)| ≤ b, drawn i.i.d. uniform each step
  (``kind=uniform``) or dᵢ(t) = b·sin(2π·0.5 Hz·t + φᵢ) with random phases (``kind=sinusoid``);
- ``params`` {name: factor}: a physical constant of the system scaled by factor;
- ``noise`` σ: Gaussian noise of std σ·half-width(U) added to the applied control;
- ``delay`` k: the controller's δu reaches the plant k steps late (δu = 0 before), the
  reference's feed-forward u* on time: latency in sensing and computation, with u* scheduled;
- ``command_delay`` k: the whole command u = u* + δu reaches the plant k steps late (u = 0,
  clipped to U, before the first arrives: no command yet, which is rest for a ground robot
  and no thrust for a flyer): latency in the actuation, which delays the feed-forward too.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass, field

import torch
from torch import Tensor

from cac.eval.controllers import Controller
from cac.sim.tracking import Observation, check_seed
from cac.systems.base import ControlAffineSystem

DISTURBANCE_KINDS = ("uniform", "sinusoid")
SINUSOID_HZ = 0.5


@dataclass(frozen=True)
class Perturbation:
    disturbance: float = 0.0
    kind: str = "uniform"
    params: dict[str, float] = field(default_factory=dict)
    noise: float = 0.0
    delay: int = 0
    command_delay: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("disturbance", "noise"):
            value = getattr(self, name)
            if not 0 <= value < math.inf:
                raise ValueError(f"perturbation {name} must be finite and >= 0, got {value}")
        check_seed(self.seed, "perturbation seed")
        if self.kind not in DISTURBANCE_KINDS:
            raise ValueError(
                f"unknown disturbance kind {self.kind!r}; choose one of: "
                + ", ".join(DISTURBANCE_KINDS)
            )
        for name in ("delay", "command_delay"):
            if getattr(self, name) < 0:
                raise ValueError(f"perturbation {name} must be >= 0, got {getattr(self, name)}")
        if self.delay > 0 and self.command_delay > 0:
            raise ValueError(
                "perturbation delay (of the feedback) and command_delay (of the whole command) "
                "are two models of one latency; give one"
            )
        for name, factor in self.params.items():
            if not 0 < factor < math.inf:
                raise ValueError(
                    f"perturbation factor of {name} must be positive and finite, got {factor}"
                )

    @property
    def is_nominal(self) -> bool:
        return (
            self.disturbance == 0
            and not self.params
            and self.noise == 0
            and self.delay == 0
            and self.command_delay == 0
        )

    def spec(self) -> str:
        """The canonical ``--perturb`` text: :func:`parse_perturbation` of it perturbs as ``self``.

        Only what changes the plant is named, in a fixed order (constants sorted), so two
        spellings of one perturbation give one text; ``""`` when nominal. The seed is named
        only where something random (a disturbance, noise) uses it.
        """
        if self.is_nominal:
            return ""
        items = []
        if self.disturbance > 0:
            items += [f"disturbance={self.disturbance!r}", f"kind={self.kind}"]
        items += [f"{name}={factor!r}" for name, factor in sorted(self.params.items())]
        if self.noise > 0:
            items.append(f"noise={self.noise!r}")
        if self.delay > 0:
            items.append(f"delay={self.delay}")
        if self.command_delay > 0:
            items.append(f"command_delay={self.command_delay}")
        if self.seed != 0 and (self.disturbance > 0 or self.noise > 0):
            items.append(f"seed={self.seed}")
        return ",".join(items)


def parse_perturbation(text: str) -> Perturbation:
    """``"disturbance=0.1,kind=sinusoid,mass=1.2,noise=0.05,delay=2,seed=0"``.

    Keys other than disturbance, kind, noise, delay, command_delay and seed name a physical
    constant to scale.
    """
    values: dict[str, object] = {}
    params: dict[str, float] = {}
    for item in filter(None, (p.strip() for p in text.split(","))):
        key, sep, raw = item.partition("=")
        if not sep:
            raise ValueError(f"perturbation entries are key=value, got {item!r}")
        if key in ("delay", "command_delay", "seed"):
            try:
                whole = float(raw)
            except ValueError:
                whole = math.nan
            if not whole.is_integer():
                raise ValueError(f"perturbation {key} must be an integer, got {raw!r}")
            values[key] = int(whole)
            continue
        try:
            if key == "kind":
                values[key] = raw
            elif key in ("disturbance", "noise"):
                values[key] = float(raw)
            else:
                params[key] = float(raw)
        except ValueError:
            raise ValueError(f"perturbation {key} needs a number, got {raw!r}") from None
    return Perturbation(params=params, **values)  # type: ignore[arg-type]


class DisturbedSystem(ControlAffineSystem):
    """``base`` with an additive disturbance: xdot(x, u) = f + Bu + d(t).

    The tracking simulator calls :meth:`xdot` exactly once per step, so each call advances the
    disturbance clock by dt; :meth:`f` and :meth:`B` stay those of the base system.
    """

    def __init__(self, base: ControlAffineSystem, bound: float, kind: str, seed: int) -> None:
        # Params is a ClassVar of each system class; a disturbed system takes its base's per
        # instance (mypy forbids assigning a ClassVar through an instance).
        self.Params = type(base.params)  # type: ignore[misc]
        super().__init__(base.params, spec=base.spec)
        self.base, self.bound, self.kind = base, bound, kind
        self.generator = torch.Generator().manual_seed(seed)
        self.calls = 0
        self._phase: Tensor | None = None

    def __repr__(self) -> str:
        return f"Disturbed({self.base!r}, {self.kind} ≤ {self.bound})"

    def f(self, x: Tensor) -> Tensor:
        return self.base.f(x)

    def B(self, x: Tensor) -> Tensor:
        return self.base.B(x)

    def disturbance(self, shape: torch.Size, like: Tensor) -> Tensor:
        """d(t) for the current step: (N, n), |dᵢ| ≤ bound."""
        if self.kind == "uniform":
            d = 2 * torch.rand(shape, generator=self.generator, dtype=like.dtype) - 1
        else:
            if self._phase is None or self._phase.shape != shape:
                phase = torch.rand(shape, generator=self.generator, dtype=like.dtype)
                self._phase = 2 * math.pi * phase
            t = self.calls * self.dt
            d = torch.sin(2 * math.pi * SINUSOID_HZ * t + self._phase.to(like.dtype))
        return self.bound * d

    def xdot(self, x: Tensor, u: Tensor) -> Tensor:
        d = self.disturbance(x.shape, x)
        self.calls += 1
        return self.base.xdot(x, u) + d


class PerturbedController:
    """``controller`` seen through a k-step delay (of δu, or with ``whole`` of u* + δu) and
    Gaussian actuator noise."""

    def __init__(
        self,
        controller: Controller,
        system: ControlAffineSystem,
        delay: int,
        noise: float,
        seed: int,
        whole: bool = False,
    ) -> None:
        self.controller, self.delay, self.noise, self.whole = controller, delay, noise, whole
        self.scale = (system.u_max - system.u_min) / 2
        self.generator = torch.Generator().manual_seed(seed + 1)
        self.queue: deque[Tensor] = deque(maxlen=delay + 1)

    def __call__(self, obs: Observation) -> Tensor:
        du = self.controller(obs)
        # What is late: δu, or the whole u* + δu; the simulator adds today's u* back.
        offset = obs.u_ref if self.whole else torch.zeros_like(du)
        self.queue.append(du + offset)
        sent = self.queue[0] if len(self.queue) > self.delay else torch.zeros_like(du)
        applied = sent - offset
        if self.noise > 0:
            z = torch.randn(du.shape, generator=self.generator, dtype=du.dtype)
            applied = applied + self.noise * self.scale.to(du) * z
        return applied


def perturb(
    system: ControlAffineSystem, controller: Controller, perturbation: Perturbation
) -> tuple[ControlAffineSystem, Controller]:
    """The plant and controller to evaluate under ``perturbation`` (unchanged when nominal)."""
    p = perturbation
    plant = system
    if p.params:
        known = {f.name for f in dataclasses.fields(system.Params)}
        unknown = sorted(set(p.params) - known)
        if unknown:
            raise ValueError(
                f"{system.name} has no constant {', '.join(unknown)}; its constants are: "
                f"{', '.join(sorted(known)) or 'none'}"
            )
        plant = system.with_params(
            **{name: getattr(system.params, name) * factor for name, factor in p.params.items()}
        )
    if p.disturbance > 0:
        plant = DisturbedSystem(plant, p.disturbance, p.kind, p.seed)
    if p.delay > 0 or p.command_delay > 0 or p.noise > 0:
        whole = p.command_delay > 0
        delay = p.command_delay if whole else p.delay
        controller = PerturbedController(controller, system, delay, p.noise, p.seed, whole)
    return plant, controller
