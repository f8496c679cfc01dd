"""Tracking metrics of SPEC §10: normalised error, MAUC and confidence intervals."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def normalised_error(error_norm: Tensor) -> Tensor:
    """eₜ = ‖xₜ − x*ₜ‖ / ‖x₀ − x*₀‖. error_norm: (E, T + 1) with column 0 at t = 0."""
    e0 = error_norm[:, :1]
    if bool((e0 <= 0).any()):
        bad = (e0[:, 0] <= 0).nonzero().flatten()[:8].tolist()
        raise ValueError(f"normalised error undefined: zero initial error in episode(s) {bad}")
    return error_norm / e0


def mauc(norm_error: Tensor, steps: Tensor, length: Tensor, dt: float) -> Tensor:
    """MAUC = (L / T) · dt · trapz(e₀ … e_T) per episode.

    norm_error: (E, ≥ T + 1) normalised error, padded past each episode's end (ignored);
    steps: (E,) executed steps T ≥ 1; length: (E,) reference length L in steps. → (E,)
    """
    steps, length = steps.to(torch.long), length.to(torch.long)
    if bool((steps < 1).any()):
        raise ValueError("MAUC needs at least one executed step per episode")
    if bool((steps >= norm_error.shape[1]).any()):
        raise ValueError("norm_error has fewer columns than an episode's executed steps + 1")
    trapezoids = 0.5 * (norm_error[:, 1:] + norm_error[:, :-1])  # (E, columns - 1)
    mask = torch.arange(trapezoids.shape[1]) < steps[:, None]
    area = dt * (trapezoids * mask).sum(dim=1)
    return length.to(area.dtype) / steps.to(area.dtype) * area


def mean_ci95(values: Tensor | list[float]) -> tuple[float, float | None]:
    """Mean and half-width 1.96·s/√n of its 95% interval (None for fewer than two values)."""
    if isinstance(values, Tensor):
        v = values.detach().to(torch.float64).flatten()
    else:
        v = torch.tensor(values, dtype=torch.float64).flatten()
    if v.numel() == 0:
        raise ValueError("mean_ci95 of no values")
    if not bool(torch.isfinite(v).all()):
        raise ValueError("mean_ci95 got a non-finite value")
    mean = float(v.mean())
    if v.numel() < 2:
        return mean, None
    return mean, 1.96 * float(v.std(unbiased=True)) / math.sqrt(v.numel())


def paired_t_ci95(a: list[float], b: list[float]) -> tuple[float, float | None]:
    """Mean of the paired differences a − b and the half-width t₀.₉₇₅,ₙ₋₁·s/√n of its 95%
    t interval (None for fewer than two pairs): the interval of a paired comparison over a few
    seeds, where 1.96 would be too narrow."""
    from scipy import stats

    if len(a) != len(b):
        raise ValueError(f"paired_t_ci95 needs as many a as b, got {len(a)} and {len(b)}")
    mean, half = mean_ci95([x - y for x, y in zip(a, b, strict=True)])
    if half is None:
        return mean, None
    return mean, half / 1.96 * float(stats.t.ppf(0.975, len(a) - 1))


def clustered_mean_ci95(
    values: Tensor | list[float], clusters: Tensor | list[int]
) -> tuple[float, float | None]:
    """Mean of ``values`` and the half-width of its 95% interval clustered by ``clusters``.

    Episodes of one reference are not independent draws (they share the reference), so the
    interval is 1.96·s/√R over the R per-cluster means (equal cluster sizes, as in every bank);
    None for fewer than two clusters. The mean is the plain mean of ``values``.
    """
    v = torch.as_tensor(values, dtype=torch.float64).flatten()
    c = torch.as_tensor(clusters).flatten()
    if v.shape != c.shape:
        raise ValueError(f"values {tuple(v.shape)} and clusters {tuple(c.shape)} differ in shape")
    mean, _ = mean_ci95(v)
    labels, index = torch.unique(c, return_inverse=True)
    if labels.numel() < 2:
        return mean, None
    sums = torch.zeros(labels.numel(), dtype=torch.float64).index_add_(0, index, v)
    counts = torch.zeros(labels.numel(), dtype=torch.float64).index_add_(
        0, index, torch.ones_like(v)
    )
    _, half = mean_ci95(sums / counts)
    return mean, half
