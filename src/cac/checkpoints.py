"""Network checkpoints: one tagged, atomically written format, loaded with ``weights_only``.

Every saved network is a dict ``{"kind", "config", "state_dict", "extra"}``; ``kind`` names
what it is, so loading a policy file as a metric (or any foreign file) is a clear error.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from torch import nn

from cac.io import atomic_write


def save_payload(path: str | Path, kind: str, payload: dict[str, Any]) -> None:
    """Write ``payload`` tagged with ``kind`` to ``path`` atomically."""
    atomic_write(Path(path), lambda p: torch.save({"kind": kind, **payload}, p))


def _read(path: Path, what: str) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"no {what} checkpoint at {path}")
    try:
        return torch.load(path, weights_only=True)
    except Exception as e:  # torch raises several types for truncated or foreign files
        raise ValueError(f"{path}: not a readable checkpoint ({e})") from None


def load_payload(path: str | Path, kind: str, what: str) -> dict[str, Any]:
    """The payload saved with ``kind``; ``what`` names it in errors ("policy", "metric", …)."""
    payload = _read(Path(path), what)
    if not isinstance(payload, dict) or payload.get("kind") != kind:
        raise ValueError(f"{path}: not a cac {what} checkpoint")
    return payload


def saved_kind(path: str | Path, what: str) -> str | None:
    """The ``kind`` a checkpoint was saved with; None for a file of another format."""
    payload = _read(Path(path), what)
    kind = payload.get("kind") if isinstance(payload, dict) else None
    return kind if isinstance(kind, str) else None


def save_network(
    path: str | Path, kind: str, config: Any, module: nn.Module, extra: dict[str, Any] | None
) -> None:
    """Save a network with its config dataclass (tuples stored as lists) and ``extra`` data."""
    raw = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(config).items()}
    save_payload(
        path,
        kind,
        # Cloned: a parameter may be a view of a larger tensor (a seed's row of a
        # LearnerStack), whose whole storage torch.save would otherwise write.
        {"config": raw, "state_dict": _own_storage(module.state_dict()), "extra": extra or {}},
    )


def _own_storage(state: dict[str, Any]) -> dict[str, Any]:
    return {k: v.detach().clone() if isinstance(v, torch.Tensor) else v for k, v in state.items()}


def load_network(
    path: str | Path, kind: str, what: str, build: Callable[[dict[str, Any]], nn.Module]
) -> nn.Module:
    """Rebuild a network with ``build(config)`` and load its weights, in eval mode.

    Lists in the config come back as tuples; a config or weights that do not fit is one error.
    """
    payload = load_payload(path, kind, what)
    config = {k: tuple(v) if isinstance(v, list) else v for k, v in payload["config"].items()}
    try:
        module = build(config)
        module.load_state_dict(payload["state_dict"])
    except (TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"{path}: weights do not match the saved config ({e})") from None
    return module.eval()
