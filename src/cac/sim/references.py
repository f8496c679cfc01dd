"""Reference trajectories (x*, u*): randomised sinusoidal controls rolled out by the step rule.

Paper §B.2 / SPEC §3: u*(t) = u_base + Σᵢ wᵢ sin(2π i t / T), the weights of each column drawn
from N(0, 1) and normalised to unit L2 norm over the frequencies, scaled by the system's c, and
clipped to 0.75·U. The states follow from the same Euler step as the simulator, stopping at the
reference's first termination.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from cac.sim.step_rule import clip_control, euler_step
from cac.systems.base import ControlAffineSystem


@dataclass(frozen=True)
class ReferenceBank:
    """R reference trajectories padded to a common length L_max.

    Index k of ``x`` and ``u`` is time k·dt. Beyond a reference's ``length``, states repeat its
    last valid state (they are never scored).
    """

    x: Tensor
    """x*: (R, L_max + 1, n)."""
    u: Tensor
    """u*: (R, L_max, m)."""
    length: Tensor
    """(R,) long: number of control steps before the reference's first termination (≤ L_max)."""
    _packed: Tensor = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        rows, steps = self.x.shape[:2]
        if self.u.shape[:2] != (rows, steps - 1) or self.length.shape != (rows,):
            raise ValueError("reference bank needs x (R, L+1, n), u (R, L, m) and length (R,)")
        # Rows [x*ₖ, u*ₖ] in one table, so that the simulator's per-step lookup is one gather;
        # u* is padded with its last value at k = L_max.
        u_padded = torch.cat((self.u, self.u[:, -1:]), dim=1)
        packed = torch.cat((self.x, u_padded), dim=-1).reshape(rows * steps, -1)
        object.__setattr__(self, "_packed", packed)

    @property
    def size(self) -> int:
        return self.x.shape[0]

    @property
    def max_steps(self) -> int:
        """L_max, the padded length in control steps."""
        return self.u.shape[1]

    def at(self, ref: Tensor, k: Tensor) -> tuple[Tensor, Tensor]:
        """(x*[ref, k], u*[ref, k]) for per-environment indices ref, k: (N,) → (N, n), (N, m).

        k is clamped to L_max (u* then repeats its last value).
        """
        steps, n = self.x.shape[1], self.x.shape[2]
        rows = self._packed.index_select(0, ref * steps + torch.clamp(k, max=steps - 1))
        return rows[:, :n], rows[:, n:]


def uniform(low: Tensor, high: Tensor, count: int, generator: torch.Generator) -> Tensor:
    """``count`` draws from the box [low, high]: (count, d)."""
    return low + (high - low) * torch.rand(count, low.shape[0], generator=generator)


def sinusoidal_controls(
    system: ControlAffineSystem, x_ref0: Tensor, generator: torch.Generator
) -> Tensor:
    """Reference controls u*: (R, L_max, m) for references starting at x_ref0: (R, n)."""
    spec = system.spec
    count, steps, n_freq = x_ref0.shape[0], spec.steps, spec.ref_frequencies
    n_cols = max(spec.ref_column) + 1
    weights = torch.randn(count, n_freq, n_cols, generator=generator)
    weights = weights / weights.norm(dim=1, keepdim=True)
    weights = weights[:, :, list(spec.ref_column)] * torch.tensor(spec.ref_scale)  # (R, F, m)
    t = torch.arange(steps, dtype=torch.float64) * spec.dt
    freqs = torch.arange(1, n_freq + 1, dtype=torch.float64)
    sines = torch.sin(2 * math.pi * t[:, None] * freqs[None, :] / spec.horizon).float()  # (L, F)
    u = system.reference_base(x_ref0)[:, None, :] + torch.einsum("lf,rfm->rlm", sines, weights)
    return torch.clamp(u, spec.ref_clip * system.u_min, spec.ref_clip * system.u_max)


def rollout_references(system: ControlAffineSystem, x_ref0: Tensor, u: Tensor) -> ReferenceBank:
    """Roll reference controls u: (R, L, m) out from x_ref0: (R, n) with the simulator's step rule.

    A reference ends at its first termination: if the step from x*ₖ leaves the box, its length is
    k and x*ₖ is its last state.
    """
    count, steps = u.shape[0], u.shape[1]
    x = system.wrap(x_ref0)
    alive = torch.ones(count, dtype=torch.bool)
    length = torch.full((count,), steps, dtype=torch.long)
    states = [x]
    for k in range(steps):
        x_next, terminated = euler_step(system, x, clip_control(system, u[:, k]))
        ended = alive & terminated
        length[ended] = k
        alive = alive & ~terminated
        x = torch.where(alive[:, None], x_next, x)
        states.append(x)
    if bool((length == 0).any()):
        raise RuntimeError(f"{system.name}: a reference left the state box on its first step")
    return ReferenceBank(torch.stack(states, dim=1), u.contiguous(), length)


def sample_references(
    system: ControlAffineSystem, count: int, generator: torch.Generator
) -> ReferenceBank:
    """``count`` random references: x*₀ ~ U(X₀), sinusoidal u* (SPEC §3)."""
    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    x_ref0 = uniform(system.x0_min, system.x0_max, count, generator)
    return rollout_references(system, x_ref0, sinusoidal_controls(system, x_ref0, generator))


def _turtlebot_patterns(t: Tensor) -> dict[str, tuple[Tensor, Tensor]]:
    s = torch.sin(0.5 * t)
    return {
        "sine": (torch.full_like(t, 0.15), 0.4 * s),
        "sine-speed": (0.1 + 0.05 * torch.sin(0.3 * t), 0.4 * s),
        "square": (torch.full_like(t, 0.15), 0.4 * torch.sign(s)),
        "spiral-out": (0.1 + 0.01 * t, 0.5 / (1 + t)),
        "spiral-in": (torch.clamp(0.15 - 0.01 * t, min=0.05), 0.1 + 0.05 * t),
        "straight": (torch.full_like(t, 0.1), torch.zeros_like(t)),
    }


TURTLEBOT_PATTERNS = ("sine", "sine-speed", "square", "spiral-out", "spiral-in", "straight")
"""Hand-made (v, ω) patterns of the authors' real-robot code, t in seconds (SPEC §13.3):
v = 0.15, ω = 0.4 sin 0.5t; v = 0.1 + 0.05 sin 0.3t, ω = 0.4 sin 0.5t; v = 0.15,
ω = 0.4 sign(sin 0.5t); spiral out v = 0.1 + 0.01t, ω = 0.5/(1 + t); spiral in
v = max(0.05, 0.15 − 0.01t), ω = 0.1 + 0.05t; straight v = 0.1, ω = 0. Clipped to 0.75·U."""


def pattern_references(
    system: ControlAffineSystem, pattern: str, count: int, generator: torch.Generator
) -> ReferenceBank:
    """TurtleBot3 references following a hand-made control pattern from x*₀ ~ U(X₀)."""
    if system.name != "turtlebot":
        raise ValueError(f"hand-made patterns exist for the turtlebot only, not {system.name}")
    if pattern not in TURTLEBOT_PATTERNS:
        raise ValueError(
            f"unknown pattern {pattern!r}; choose one of: {', '.join(TURTLEBOT_PATTERNS)}"
        )
    index = torch.full((count,), TURTLEBOT_PATTERNS.index(pattern), dtype=torch.long)
    return _pattern_rollouts(system, index, generator)


def mixed_pattern_references(
    system: ControlAffineSystem, count: int, generator: torch.Generator
) -> ReferenceBank:
    """``count`` TurtleBot3 references, each following a pattern drawn uniformly from
    :data:`TURTLEBOT_PATTERNS`, from x*₀ ~ U(X₀) (the ``patterns`` bank of SPEC §13.3)."""
    if system.name != "turtlebot":
        raise ValueError(f"hand-made patterns exist for the turtlebot only, not {system.name}")
    index = torch.randint(len(TURTLEBOT_PATTERNS), (count,), generator=generator)
    return _pattern_rollouts(system, index, generator)


def _pattern_rollouts(
    system: ControlAffineSystem, index: Tensor, generator: torch.Generator
) -> ReferenceBank:
    """References whose controls follow pattern ``index[r]``: (R,) long."""
    t = torch.arange(system.spec.steps, dtype=torch.float32) * system.dt
    patterns = _turtlebot_patterns(t)
    table = torch.stack(
        [torch.stack(patterns[name], dim=-1) for name in TURTLEBOT_PATTERNS]
    )  # (P, L, m)
    clip = system.spec.ref_clip
    u = torch.clamp(table[index], clip * system.u_min, clip * system.u_max)
    x0 = uniform(system.x0_min, system.x0_max, index.shape[0], generator)
    return rollout_references(system, x0, u)
