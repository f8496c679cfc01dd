"""The control-affine system interface shared by true robots and learned models.

Every consumer (simulator, reference generator, LQR, CCM losses) sees a system only through
``f(x): (N, n)``, ``B(x): (N, n, m)`` and ``B_perp(x): (N, n, n - m)`` plus the constants in its
:class:`SystemSpec` (Eq. 1 of the paper: ẋ = f(x) + B(x)u).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import torch
from torch import Tensor


@dataclass(frozen=True)
class SystemSpec:
    """Constants of one tracking task (SPEC §2–§4). Pure data: no tensors, no behaviour.

    Boxes are given as ``(lower, upper)`` tuples with one entry per state or control coordinate.
    """

    name: str
    """Registry name, e.g. ``"car"``."""
    state_names: tuple[str, ...]
    """Names of the n state coordinates, in order."""
    control_names: tuple[str, ...]
    """Names of the m control coordinates, in order."""
    x_bounds: tuple[tuple[float, ...], tuple[float, ...]]
    """State box X; leaving it along a position coordinate terminates the episode."""
    u_bounds: tuple[tuple[float, ...], tuple[float, ...]]
    """Control box U; the applied control is clipped to it."""
    x0_bounds: tuple[tuple[float, ...], tuple[float, ...]]
    """Box X₀ from which the reference's initial state x*₀ is drawn."""
    xe_bounds: tuple[tuple[float, ...], tuple[float, ...]]
    """Box Xₑ from which the initial tracking error xₑ₀ = x₀ − x*₀ is drawn."""
    dt: float
    """Euler step and control period (s)."""
    horizon: float
    """Reference duration T (s); the reference has round(T / dt) control steps."""
    position_idx: tuple[int, ...]
    """Position coordinates: reaching their bound terminates an episode."""
    u_base: tuple[float, ...]
    """Constant offset of the sinusoidal reference controls (SPEC §3)."""
    ref_scale: tuple[float, ...]
    """Scale c of each control's sinusoid (0 keeps that control at ``u_base``)."""
    ref_column: tuple[int, ...]
    """Weight column driving each control; controls with the same column share their sinusoid."""
    wrapped_idx: tuple[int, ...] = ()
    """Angles wrapped to [0, 2π) instead of clipped; their error is the wrapped difference."""
    ref_frequencies: int = 10
    """Number of sinusoids fᵢ = 1 … ref_frequencies in a reference control."""
    ref_clip: float = 0.75
    """Reference controls are clipped to ``ref_clip`` · U (paper §B.2)."""
    state_units: tuple[str, ...] = ()
    """Unit of each state coordinate (``"m"``, ``"rad"``), written into exported metadata;
    empty when not given."""
    control_units: tuple[str, ...] = ()
    """Unit of each control coordinate; empty when not given."""
    driftless: bool = False
    """f ≡ 0 by the robot's structure (a kinematic model such as the TurtleBot's). Then
    C_W1 = 2λ·B⊥ᵀWB⊥ ≻ 0 for every W, so Eq. (4) cannot hold: the CCM loss and the certificate
    use C_M alone (SPEC §13.1). A learned model keeps the flag of the robot it models."""

    def __post_init__(self) -> None:
        n, m = len(self.state_names), len(self.control_names)
        for field, size in (
            ("x_bounds", n),
            ("x0_bounds", n),
            ("xe_bounds", n),
            ("u_bounds", m),
        ):
            lo, hi = getattr(self, field)
            if len(lo) != size or len(hi) != size:
                raise ValueError(f"{self.name}: {field} must have {size} entries per side")
            if any(a > b for a, b in zip(lo, hi, strict=True)):
                raise ValueError(f"{self.name}: {field} has a lower bound above its upper bound")
        # A reference starts in X₀; outside X its first step would already leave the box.
        (x0_lo, x0_hi), (x_lo, x_hi) = self.x0_bounds, self.x_bounds
        if any(a < b for a, b in zip(x0_lo, x_lo, strict=True)) or any(
            a > b for a, b in zip(x0_hi, x_hi, strict=True)
        ):
            raise ValueError(f"{self.name}: x0_bounds must lie inside x_bounds")
        for field in ("u_base", "ref_scale", "ref_column"):
            if len(getattr(self, field)) != m:
                raise ValueError(f"{self.name}: {field} must have {m} entries")
        for field, size in (("state_units", n), ("control_units", m)):
            if getattr(self, field) and len(getattr(self, field)) != size:
                raise ValueError(f"{self.name}: {field} must be empty or have {size} entries")
        for field in ("position_idx", "wrapped_idx"):
            if any(not 0 <= i < n for i in getattr(self, field)):
                raise ValueError(f"{self.name}: {field} indexes outside the state")
        # The step wraps an angle to [0, 2π) and then clips to X: other bounds would clip it.
        for i in self.wrapped_idx:
            lo, hi = x_lo[i], x_hi[i]
            if not (math.isclose(lo, 0.0, abs_tol=1e-6) and math.isclose(hi, 2 * math.pi)):
                raise ValueError(
                    f"{self.name}: the wrapped angle {self.state_names[i]} must have x_bounds "
                    f"[0, 2π], got [{lo:g}, {hi:g}]"
                )
        if self.dt <= 0 or self.horizon < self.dt:
            raise ValueError(f"{self.name}: need 0 < dt <= horizon")

    @property
    def n(self) -> int:
        return len(self.state_names)

    @property
    def m(self) -> int:
        return len(self.control_names)

    @property
    def steps(self) -> int:
        """Control steps in a full-length reference, L_max = T / dt."""
        return round(self.horizon / self.dt)


class Bounds(NamedTuple):
    """Boxes broadcast to a batch: (N, n) or (N, m) contiguous tensors.

    Element-wise kernels on equal shapes are several times faster on CPU than broadcasting a
    row of bounds, and the simulator's step is made of such kernels.
    """

    x_min: Tensor
    x_max: Tensor
    u_min: Tensor
    u_max: Tensor
    position_lower: Tensor
    """X's lower bound on position coordinates, −∞ elsewhere: (N, n)."""
    position_upper: Tensor
    """X's upper bound on position coordinates, +∞ elsewhere: (N, n)."""


def _bound_tensor(values: tuple[float, ...]) -> Tensor:
    return torch.tensor(values, dtype=torch.float32)


@dataclass(frozen=True)
class NoParams:
    """The physical constants of a system that declares none."""


class ControlAffineSystem:
    """A robot ẋ = f(x) + B(x)u with its task constants: the base class of every system.

    A subclass, shipped or a user's own, provides:

    - ``SPEC``: a :class:`SystemSpec`, the task. Its ``name`` is the registry name (lower-case
      letters and digits); it gives the state and control names, the boxes X, U, X₀, Xₑ, ``dt``,
      the ``horizon`` T, the ``position_idx`` whose bounds end an episode, and the reference
      rule: u*(t) = ``u_base`` + ``ref_scale`` · (a sinusoid per ``ref_column``), from
      x*₀ ~ U(X₀). ``ref_scale`` 0 and X₀ = {x_eq} with f(x_eq) + B(x_eq)·u_base = 0 make a
      regulation task, x* ≡ x_eq (the Segway, the CartPole).
    - :meth:`f`: the drift, a pure batched function ``(N, n) → (N, n)`` in the dtype of x.
    - :meth:`B`: the actuation matrix ``(N, n) → (N, n, m)``, or ``constant_B`` where it does
      not depend on x.
    - optionally ``Params``, a frozen dataclass of physical constants with defaults (the names
      ``with_params`` and ``--perturb`` scale; none by default), and :meth:`reference_base`
      where u_base depends on x*₀.

    B⊥ (an orthonormal basis of the null space of Bᵀ, by SVD), the Euler step, state errors and
    angle wrapping are derived here once. :func:`cac.systems.register_system` checks a subclass
    on a test state and registers it; ``make_system("module:Class")`` does so for a class
    outside the package.
    """

    SPEC: ClassVar[SystemSpec]
    Params: ClassVar[type] = NoParams
    constant_B: Tensor | None = None
    """B as an (n, m) float64 matrix where it does not depend on x (xdot then skips a batched
    matmul); cast to the dtype of x on use, so float64 computations stay exact."""

    def __init__(self, params: Any | None = None, *, spec: SystemSpec | None = None) -> None:
        self.spec = self.SPEC if spec is None else spec
        self.params = self.Params() if params is None else params
        if not isinstance(self.params, self.Params):
            raise TypeError(f"{self.spec.name}: params must be {self.Params.__name__}")
        s = self.spec
        self.x_min, self.x_max = (_bound_tensor(b) for b in s.x_bounds)
        self.u_min, self.u_max = (_bound_tensor(b) for b in s.u_bounds)
        self.x0_min, self.x0_max = (_bound_tensor(b) for b in s.x0_bounds)
        self.xe_min, self.xe_max = (_bound_tensor(b) for b in s.xe_bounds)
        self.u_base = _bound_tensor(s.u_base)
        is_position = torch.zeros(s.n, dtype=torch.bool)
        is_position[list(s.position_idx)] = True
        # Termination bounds: X along position coordinates, unbounded along the others.
        self.position_lower = torch.where(is_position, self.x_min, -torch.inf)
        self.position_upper = torch.where(is_position, self.x_max, torch.inf)
        self._bounds: dict[tuple[int, torch.dtype, torch.device], Bounds] = {}
        self.wrapped_mask = torch.zeros(s.n, dtype=torch.bool)
        self.wrapped_mask[list(s.wrapped_idx)] = True

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.params})"

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def n(self) -> int:
        return self.spec.n

    @property
    def m(self) -> int:
        return self.spec.m

    @property
    def dt(self) -> float:
        return self.spec.dt

    def bounds(self, x: Tensor) -> Bounds:
        """The boxes broadcast to the batch, dtype and device of x: (N, n), cached."""
        key = (x.shape[0], x.dtype, x.device)
        if key not in self._bounds:
            rows = (
                self.x_min,
                self.x_max,
                self.u_min,
                self.u_max,
                self.position_lower,
                self.position_upper,
            )
            self._bounds[key] = Bounds(*(r.to(x).expand(x.shape[0], -1).contiguous() for r in rows))
        return self._bounds[key]

    def with_params(self, **overrides: float) -> ControlAffineSystem:
        """The same system with some physical constants replaced (model-mismatch studies)."""
        known = {f.name for f in dataclasses.fields(self.Params)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(
                f"{self.name} has no constant {', '.join(unknown)}; "
                f"its constants are: {', '.join(sorted(known)) or 'none'}"
            )
        return type(self)(dataclasses.replace(self.params, **overrides))

    def f(self, x: Tensor) -> Tensor:
        """Drift f(x). x: (N, n) → (N, n)."""
        raise NotImplementedError

    def B(self, x: Tensor) -> Tensor:
        """Actuation matrix B(x). x: (N, n) → (N, n, m)."""
        if self.constant_B is not None:
            return constant_matrix(self.constant_B, x)
        raise NotImplementedError

    def B_perp(self, x: Tensor) -> Tensor:
        """Orthonormal basis of the null space of B(x)ᵀ. x: (N, n) → (N, n, n − m)."""
        return null_space_basis(self.B(x))

    def xdot(self, x: Tensor, u: Tensor) -> Tensor:
        """ẋ = f(x) + B(x)u. x: (N, n), u: (N, m) → (N, n)."""
        if self.constant_B is not None:
            return self.f(x) + u @ self.constant_B.to(x).T
        return self.f(x) + torch.bmm(self.B(x), u.unsqueeze(-1)).squeeze(-1)

    def reference_base(self, x_ref0: Tensor) -> Tensor:
        """u_base of the sinusoidal reference for references starting at x_ref0: (N, n) → (N, m).

        Constant for most systems; NeuralLander overrides it to cancel F_a at x*₀.
        """
        return self.u_base.to(x_ref0).expand(x_ref0.shape[0], self.m)

    def wrap(self, x: Tensor) -> Tensor:
        """Wrap the declared angle coordinates of x: (N, n) to [0, 2π)."""
        if not self.spec.wrapped_idx:
            return x
        return torch.where(self.wrapped_mask.to(x.device), torch.remainder(x, 2 * math.pi), x)

    def state_error(self, x: Tensor, x_ref: Tensor) -> Tensor:
        """Tracking error δx = x − x* with wrapped angles mapped to (−π, π]. (N, n) → (N, n)."""
        if not self.spec.wrapped_idx:
            return x - x_ref
        return wrapped_difference(x, x_ref, self.wrapped_mask)


def wrapped_difference(x: Tensor, x_ref: Tensor, wrapped: Tensor) -> Tensor:
    """x − x* with the coordinates where ``wrapped``: (n,) bool is set mapped to (−π, π]."""
    e = x - x_ref
    # π − ((π − e) mod 2π) lies in (−π, π] and equals e modulo 2π.
    e_wrapped = math.pi - torch.remainder(math.pi - e, 2 * math.pi)
    return torch.where(wrapped.to(e.device), e_wrapped, e)


def null_space_basis(B: Tensor) -> Tensor:
    """Left singular vectors of B beyond its column count: a basis B⊥ with B⊥ᵀB = 0.

    B: (N, n, m) of full column rank → (N, n, n − m), orthonormal columns (paper §3.1).
    """
    U, _, _ = torch.linalg.svd(B, full_matrices=True)
    return U[..., B.shape[-1] :]


def constant_matrix(matrix: Tensor, x: Tensor) -> Tensor:
    """A state-independent matrix as a (N, ...) view in the dtype and device of x."""
    return matrix.to(x).expand(x.shape[0], *matrix.shape)
