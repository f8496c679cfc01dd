"""S actor-critic pairs trained as one batch: seeds as a leading tensor dimension (issue 14).

A :class:`LearnerStack` keeps the parameters of S (policy, critic) pairs of one shape in one
(S, P) tensor, with their Adam moments beside it. Each pair's modules keep working as ordinary
``nn.Module``\\ s: their parameters are views of their row, so validation, saving, export and
CAC's closed loop see every update. The hot path, the forward and backward pass of a PPO
minibatch and the optimiser step, runs once for all S seeds as batched matrix products
(``baddbmm``) and a handful of elementwise operations on (S, P) tensors, instead of S × (layers
+ parameters) small operations.

The mathematics is each seed's own: Adam (torch's fused kernel) with a per-seed step count (a
seed whose update stopped at the KL target takes no step), gradients clipped to a global norm
per seed and per network, and optimiser state that reads and writes the format of
``torch.optim.Adam`` (so run checkpoints are unchanged). One seed is the stack of one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from cac.models.policy import Critic, GaussianPolicy
from cac.sim.tracking import Observation

PARTS = ("policy", "critic")
"""The two networks of a pair, in the order of their columns in the stack."""


@dataclass(frozen=True)
class _Slot:
    """One parameter's columns [start, stop) of the stack."""

    part: int
    """0: the policy, 1: the critic."""
    name: str
    """Its name in the network's ``named_parameters``."""
    shape: tuple[int, ...]
    start: int
    stop: int


def _set_parameter(module: nn.Module, name: str, value: nn.Parameter) -> None:
    *path, leaf = name.split(".")
    owner = module
    for part in path:
        owner = getattr(owner, part)
    setattr(owner, leaf, value)


def _linear(h: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """h Wᵀ + b per seed: h (S, B, in), W (S, out, in), b (S, out) → (S, B, out).

    A layer of one output is a product and a sum, not a batched matrix product: ``baddbmm``
    takes another kernel for one matrix than for several when the output is a vector, and
    then a seed alone would not be, to the bit, the same seed in a batch.
    """
    if weight.shape[1] == 1:
        return (h * weight).sum(-1, keepdim=True) + bias.unsqueeze(1)
    return torch.baddbmm(bias.unsqueeze(1), h, weight.transpose(1, 2))


def _adam_groups(lr: float, betas: tuple[float, float], eps: float, count: int) -> list[dict]:
    """``param_groups`` exactly as ``torch.optim.Adam`` writes them (keys of this torch)."""
    probe = torch.optim.Adam([nn.Parameter(torch.zeros(1))], lr=lr, betas=betas, eps=eps)
    group = dict(probe.state_dict()["param_groups"][0])
    group["params"] = list(range(count))
    return [group]


class LearnerStack:
    """S (policy, critic) pairs of one architecture, their parameters and Adam moments (S, P).

    Building a stack copies the pairs' current parameters in and rebinds every module's
    parameters to views of its row; the stack a pair was in before stops being used. Adam's
    first and second moments and step counts (:attr:`exp_avg`, :attr:`exp_avg_sq`,
    :attr:`steps`) start at zero, or are copied with :meth:`load_optimiser` /
    :meth:`from_stacks`.
    """

    def __init__(
        self,
        pairs: Sequence[tuple[GaussianPolicy, Critic]],
        lr: tuple[float, float],
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        if not pairs:
            raise ValueError("a learner stack needs at least one (policy, critic) pair")
        self.pairs = list(pairs)
        self.lr, self.betas, self.eps = lr, betas, eps
        self.slots: list[_Slot] = []
        start = 0
        for part, module in enumerate(self.pairs[0]):
            for name, p in module.named_parameters():
                self.slots.append(_Slot(part, name, tuple(p.shape), start, start + p.numel()))
                start += p.numel()
        self.split = next(s.start for s in self.slots if s.part == 1)
        """Columns [0, split) hold the policy, [split, P) the critic."""
        S, P = len(self.pairs), start
        self.flat = torch.empty(S, P)
        for s, pair in enumerate(self.pairs):
            self._check_shape(pair, s)
            for slot in self.slots:
                param = dict(pair[slot.part].named_parameters())[slot.name]
                self.flat[s, slot.start : slot.stop] = param.detach().reshape(-1)
        self.exp_avg = torch.zeros(S, P)
        self.exp_avg_sq = torch.zeros(S, P)
        # Per network and seed, as torch's fused Adam reads and increments them.
        self._step_counts = torch.zeros(2, S)
        for s, pair in enumerate(self.pairs):
            for slot in self.slots:
                view = self.flat[s, slot.start : slot.stop].view(slot.shape)
                _set_parameter(pair[slot.part], slot.name, nn.Parameter(view))
        # Leaves for the batched forward: views of the same storage, one (S, *shape) per slot.
        self.leaves = [
            self.flat.detach()[:, s.start : s.stop].view(S, *s.shape).requires_grad_()
            for s in self.slots
        ]
        self._by_name = {
            (s.part, s.name): leaf for s, leaf in zip(self.slots, self.leaves, strict=True)
        }

    def _check_shape(self, pair: tuple[GaussianPolicy, Critic], index: int) -> None:
        if pair[0].config.bound_mean != self.pairs[0][0].config.bound_mean:
            raise ValueError(
                f"learner {index}'s policy bounds its mean and learner 0's does not, "
                "or the other way round"
            )
        for part, module in enumerate(pair):
            shapes = [(n, tuple(p.shape)) for n, p in module.named_parameters()]
            wanted = [(s.name, s.shape) for s in self.slots if s.part == part]
            if shapes != wanted:
                raise ValueError(
                    f"learner {index}'s {PARTS[part]} has another architecture than learner 0's"
                )

    @property
    def size(self) -> int:
        """S, the number of pairs."""
        return len(self.pairs)

    @classmethod
    def from_stacks(
        cls,
        members: Sequence[tuple[LearnerStack, int]],
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> LearnerStack:
        """A stack of the pairs ``(stack, row)``, their parameters and Adam state carried over."""
        first = members[0][0]
        stack = cls([m.pairs[row] for m, row in members], first.lr, betas, eps)
        for s, (m, row) in enumerate(members):
            stack.exp_avg[s] = m.exp_avg[row]
            stack.exp_avg_sq[s] = m.exp_avg_sq[row]
            stack._step_counts[:, s] = m._step_counts[:, row]
        return stack

    def _mlp(self, part: int, net: nn.Sequential, h: Tensor) -> Tensor:
        """``net`` applied to (S, B, in) with every seed's own weights: (S, B, out)."""
        for index, layer in enumerate(net):
            if isinstance(layer, nn.Linear):
                weight = self._by_name[(part, f"net.{index}.weight")]
                bias = self._by_name[(part, f"net.{index}.bias")]
                h = _linear(h, weight, bias)
            else:
                h = layer(h)
        return h

    def features(self, obs: Observation) -> Tensor:
        """The encoded observation (S, B, 3n + m + 1) of fields (S, B, ·); the policy's and the
        critic's encoders are the same fixed function of the system, so it serves both."""
        return self.pairs[0][0].encoder(*obs)

    def mean(self, features: Tensor) -> Tensor:
        """μ: (S, B, m), the policies' mean δu."""
        policy = self.pairs[0][0]
        return policy.output(features, self._mlp(0, policy.net, features))

    def mean_and_gain(self, features: Tensor, d_features: Tensor) -> tuple[Tensor, Tensor]:
        """μ: (S, B, m) and its gain K = ∂μ/∂x: (S, B, m, n), from the features (S, B, d) and
        their Jacobian ∂features/∂x (S, B, d, n), by forward tangents through the actor's
        Linear and Tanh layers (one batched product per layer, not one pass per coordinate);
        differentiable in the parameters."""
        policy = self.pairs[0][0]
        S, B, d, n = d_features.shape
        h = features
        tangent = d_features.transpose(2, 3).reshape(S, B * n, d)  # row b·n + k: ∂/∂xₖ at b
        for index, layer in enumerate(policy.net):
            if isinstance(layer, nn.Linear):
                weight = self._by_name[(0, f"net.{index}.weight")]
                bias = self._by_name[(0, f"net.{index}.bias")]
                h = _linear(h, weight, bias)
                tangent = _linear(tangent, weight, torch.zeros_like(bias))
            elif isinstance(layer, nn.Tanh):
                h = torch.tanh(h)
                tangent = (1 - h * h).repeat_interleave(n, dim=1) * tangent
            else:
                raise TypeError(f"no tangent rule for a {type(layer).__name__} layer")
        slope = policy.output_slope(features, h).repeat_interleave(n, dim=1)
        gain = (slope * tangent).reshape(S, B, n, -1).transpose(2, 3)
        return policy.output(features, h), gain

    def frozen_mean(self) -> Callable[[Observation], Tensor]:
        """μ of observation fields (S, N, ·) → (S, N, m) with today's parameters, for a
        collection during which they do not change: the weights are transposed into
        contiguous copies once, not at every step."""
        policy = self.pairs[0][0]
        layers: list[tuple[Tensor, Tensor] | nn.Module] = []
        with torch.no_grad():
            for index, layer in enumerate(policy.net):
                if isinstance(layer, nn.Linear):
                    weight = self._by_name[(0, f"net.{index}.weight")].detach()
                    bias = self._by_name[(0, f"net.{index}.bias")].detach()
                    if weight.shape[1] == 1:
                        layers.append((weight, bias))
                    else:
                        layers.append((weight.transpose(1, 2).contiguous(), bias.unsqueeze(1)))
                else:
                    layers.append(layer)

        def mean(obs: Observation) -> Tensor:
            features = h = policy.encoder(*obs)
            for layer in layers:
                if not isinstance(layer, tuple):
                    h = layer(h)
                elif layer[0].shape[1] == 1:  # (S, 1, in): see _linear
                    h = _linear(h, *layer)
                else:
                    h = torch.baddbmm(layer[1], h, layer[0])
            return policy.output(features, h)

        return mean

    def log_std(self) -> Tensor:
        """log σ of δu: (S, m)."""
        policy = self.pairs[0][0]
        return policy.encoder.u_scale.log() + self._by_name[(0, "log_std")]

    def value(self, features: Tensor) -> Tensor:
        """V: (S, B), the critics' values."""
        return self._mlp(1, self.pairs[0][1].net, features).squeeze(-1)

    def gradients(self, loss: Tensor) -> Tensor:
        """∂loss/∂θ of every seed's parameters as one (S, P) tensor."""
        grads = torch.autograd.grad(loss, self.leaves)
        return torch.cat([g.reshape(self.size, -1) for g in grads], dim=1)

    def clip_(self, grads: Tensor, max_norm: float) -> None:
        """Scale each seed's policy and critic gradients, separately, to global norm ≤
        ``max_norm`` (``nn.utils.clip_grad_norm_`` per network and seed); in place."""
        for part in (grads[:, : self.split], grads[:, self.split :]):
            norm = torch.linalg.vector_norm(part, dim=1, keepdim=True)
            part.mul_((max_norm / (norm + 1e-6)).clamp(max=1.0))

    def adam_step_(self, grads: Tensor, active: Tensor | None = None) -> None:
        """One Adam step (``torch.optim.Adam``'s update, per seed, fused) of the seeds in
        ``active`` ((S,) bool; all when None); the others' parameters and moments stay as they
        are."""
        rows = range(self.size) if active is None else active.nonzero().flatten().tolist()
        if not rows:
            return
        beta1, beta2 = self.betas
        for part, columns in enumerate((slice(0, self.split), slice(self.split, None))):
            steps = [self._step_counts[part, s] for s in rows]
            torch._foreach_add_(steps, 1.0)
            torch._fused_adam_(
                [self.flat[s, columns] for s in rows],
                [grads[s, columns] for s in rows],
                [self.exp_avg[s, columns] for s in rows],
                [self.exp_avg_sq[s, columns] for s in rows],
                [],
                steps,
                lr=self.lr[part],
                beta1=beta1,
                beta2=beta2,
                weight_decay=0.0,
                eps=self.eps,
                amsgrad=False,
                maximize=False,
            )

    @property
    def steps(self) -> Tensor:
        """Adam steps taken by each seed: (S,) (its policy and critic step together)."""
        return self._step_counts[0].clone()

    def optimiser_state(self, row: int, part: int) -> dict[str, Any]:
        """Seed ``row``'s Adam state of network ``part`` in ``torch.optim.Adam``'s format."""
        slots = [s for s in self.slots if s.part == part]
        state: dict[int, dict[str, Tensor]] = {}
        if self._step_counts[part, row] > 0:
            step = torch.tensor(float(self._step_counts[part, row]))
            for i, s in enumerate(slots):
                state[i] = {
                    "step": step.clone(),
                    "exp_avg": self.exp_avg[row, s.start : s.stop].view(s.shape).clone(),
                    "exp_avg_sq": self.exp_avg_sq[row, s.start : s.stop].view(s.shape).clone(),
                }
        groups = _adam_groups(self.lr[part], self.betas, self.eps, len(slots))
        return {"state": state, "param_groups": groups}

    def load_optimiser(self, row: int, part: int, saved: dict[str, Any]) -> None:
        """Restore what :meth:`optimiser_state` wrote (or ``torch.optim.Adam`` saved)."""
        slots = [s for s in self.slots if s.part == part]
        groups, state = saved["param_groups"], saved["state"]
        if len(groups) != 1 or len(groups[0]["params"]) != len(slots):
            raise ValueError(f"the saved {PARTS[part]} optimiser holds other parameters")
        if not state:
            steps = 0.0
            self.exp_avg[row, slots[0].start : slots[-1].stop] = 0
            self.exp_avg_sq[row, slots[0].start : slots[-1].stop] = 0
        else:
            counts = {float(entry["step"]) for entry in state.values()}
            if len(state) != len(slots) or len(counts) != 1:
                raise ValueError(f"the saved {PARTS[part]} optimiser state is incomplete")
            steps = counts.pop()
            for i, s in enumerate(slots):
                entry = state[i]
                for name, dst in (("exp_avg", self.exp_avg), ("exp_avg_sq", self.exp_avg_sq)):
                    if tuple(entry[name].shape) != s.shape:
                        raise ValueError(f"the saved {PARTS[part]} optimiser has other shapes")
                    dst[row, s.start : s.stop] = entry[name].reshape(-1)
        self._step_counts[part, row] = steps
