"""SD-LQR (Richards, Slotine, Azizan, Pavone, ICML 2023; SPEC §9).

A learned state-dependent factorisation of the learned model around the reference,

    f̂(x) − f̂(x*) ≈ A_f(x, x*)·e,   b̂ⱼ(x) − b̂ⱼ(x*) ≈ B_fⱼ(x, x*)·e,   e = x − x*,

gives the error dynamics ė ≈ (A_f + Σⱼ u*ⱼ B_fⱼ) e + B̂(x) δu; each step solves the CARE for
that pair and applies δu = −R⁻¹B̂ᵀP e.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

import torch
from torch import Tensor, nn

from cac.checkpoints import load_network, save_payload
from cac.control.lqr import LQRConfig, RiccatiController
from cac.models.mlp import mlp
from cac.models.policy import ObservationEncoder
from cac.sim.references import uniform
from cac.sim.tracking import Observation
from cac.systems import make_system
from cac.systems.base import ControlAffineSystem


class SDCFactorisation(nn.Module):
    """(x, x*) → A_f: (N, n, n) and B_f: (N, m, n, n), scaled to the model's units."""

    # Registered buffers, declared so that they type as tensors rather than modules.
    A_scale: Tensor
    B_scale: Tensor

    def __init__(
        self, system: ControlAffineSystem, xdot_scale: Tensor, hidden: tuple[int, ...]
    ) -> None:
        super().__init__()
        self.system_name, self.hidden = system.name, tuple(hidden)
        n, m = system.n, system.m
        self.n, self.m = n, m
        self.encoder = ObservationEncoder(system)
        self.net = mlp(2 * n, hidden, n * n * (1 + m))
        e_scale = self.encoder.e_scale
        # A_f[i, k] ~ ẋᵢ / eₖ and B_fⱼ[i, k] ~ ẋᵢ / (uⱼ eₖ).
        self.register_buffer("A_scale", xdot_scale.float()[:, None] / e_scale[None, :])
        u_scale = self.encoder.u_scale
        self.register_buffer("B_scale", self.A_scale[None] / u_scale[:, None, None])

    def forward(self, x: Tensor, x_ref: Tensor) -> tuple[Tensor, Tensor]:
        enc = self.encoder
        z = torch.cat(((x - enc.x_center) / enc.x_scale, (x_ref - enc.x_center) / enc.x_scale), -1)
        raw = self.net(z).reshape(-1, 1 + self.m, self.n, self.n)
        return raw[:, 0] * self.A_scale, raw[:, 1:] * self.B_scale


def sdc_residuals(
    sdc: SDCFactorisation, model: ControlAffineSystem, x: Tensor, x_ref: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Factorisation errors and targets: (f̂(x) − f̂(x*) − A_f e, Δf, Δb − B_f e, Δb)."""
    e = model.state_error(x, x_ref)
    with torch.no_grad():
        delta_f = model.f(x) - model.f(x_ref)
        delta_b = (model.B(x) - model.B(x_ref)).transpose(1, 2)  # (N, m, n): Δbⱼ
    A_f, B_f = sdc(x, x_ref)
    res_f = delta_f - torch.einsum("nik,nk->ni", A_f, e)
    res_b = delta_b - torch.einsum("njik,nk->nji", B_f, e)
    return res_f, delta_f, res_b, delta_b


def _pairs(
    system: ControlAffineSystem, states: Tensor, count: int, generator: torch.Generator
) -> tuple[Tensor, Tensor]:
    """x from the data states; x* = clip_X(x − e), e ~ U(Xₑ) (at least 10% of X where Xₑ is 0)."""
    x = states[torch.randint(states.shape[0], (count,), generator=generator)]
    half = torch.maximum((system.xe_max - system.xe_min) / 2, 0.1 * (system.x_max - system.x_min))
    e = uniform(-half, half, count, generator)
    return x, system.wrap(torch.clamp(x - e, system.x_min, system.x_max))


def fit_sdc(
    model: ControlAffineSystem,
    states: Tensor,
    hidden: tuple[int, ...] = (128, 128),
    steps: int = 3000,
    batch: int = 1024,
    lr: float = 1e-3,
    seed: int = 0,
) -> tuple[SDCFactorisation, dict[str, float]]:
    """Fit A_f, B_fⱼ to the learned ``model`` on pairs around the dynamics data ``states``."""
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    xdot_scale = getattr(getattr(model, "model", None), "xdot_scale", torch.ones(model.n))
    sdc = SDCFactorisation(model, xdot_scale, hidden)
    optimiser = torch.optim.Adam(sdc.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, steps)
    norm = xdot_scale.float()
    for _ in range(steps):
        x, x_ref = _pairs(model, states, batch, generator)
        res_f, _, res_b, _ = sdc_residuals(sdc, model, x, x_ref)
        loss = ((res_f / norm) ** 2).sum(-1).mean() + ((res_b / norm) ** 2).sum((-1, -2)).mean()
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        schedule.step()
    x, x_ref = _pairs(model, states, 4096, torch.Generator().manual_seed(seed + 1))
    with torch.no_grad():
        res_f, delta_f, res_b, delta_b = sdc_residuals(sdc, model, x, x_ref)
    # One relative error over (Δf, Δb): Δb vanishes for a state-independent B.
    residual = torch.sqrt(res_f.square().sum() + res_b.square().sum())
    target = torch.sqrt(delta_f.square().sum() + delta_b.square().sum()).clamp_min(1e-12)
    metrics = {
        "heldout_rel_error": float(residual / target),
        "heldout_f_rel_error": float(res_f.norm() / delta_f.norm().clamp_min(1e-12)),
    }
    return sdc.eval(), metrics


class SDLQRController(RiccatiController):
    """δu = −R⁻¹B̂(x)ᵀP e with P from the CARE of (A_f + Σⱼ u*ⱼ B_fⱼ, B̂(x)) at every step."""

    def __init__(
        self, model: ControlAffineSystem, sdc: SDCFactorisation, config: Any | None = None
    ) -> None:
        q, r = (1.0, 1.0) if config is None else (config.q, config.r)
        super().__init__(model, LQRConfig(q, r))
        self.sdc = sdc

    def linearisation(self, obs: Observation) -> tuple[Tensor, Tensor, Tensor]:
        # The pair depends on x itself, so every environment has its own point.
        x, x_ref, u_ref = (f.float() for f in obs[:3])
        with torch.no_grad():
            A_f, B_f = self.sdc(x, x_ref)
            A = A_f + torch.einsum("nj,njik->nik", u_ref, B_f)
            B = self.model.B(x)
        return A, B, torch.arange(x.shape[0])


def save_sdc(path: str | Path, sdc: SDCFactorisation, metrics: dict[str, float]) -> None:
    config = {"system": sdc.system_name, "hidden": list(sdc.hidden)}
    save_payload(
        path, "cac-sdc", {"config": config, "state_dict": sdc.state_dict(), "extra": metrics}
    )


def load_sdc(path: str | Path) -> SDCFactorisation:
    def build(config: dict[str, Any]) -> SDCFactorisation:
        system = make_system(config["system"])
        return SDCFactorisation(system, torch.ones(system.n), tuple(config["hidden"]))

    # load_network returns what build() made, an SDCFactorisation.
    return cast(SDCFactorisation, load_network(path, "cac-sdc", "SD-LQR factorisation", build))
