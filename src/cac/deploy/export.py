"""Export a trained run's controller as one ONNX graph plus a metadata JSON.

The graph takes (x, x_ref, u_ref, t) for a batch of states (B may be 1) and returns the
*applied* control u = clip_U(u* + δu), with the policy's normalisation inside it.
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from cac.deploy.units import units_of
from cac.io import atomic_write, write_json
from cac.models.policy import FeedbackPolicy

METADATA_FORMAT = "cac-onnx-controller-1"
INPUTS = ("x", "x_ref", "u_ref", "t")


class AppliedControl(nn.Module):
    """u = clip_U(u* + δu(x, x*, u*, t)) around a policy's deterministic mean."""

    policy: FeedbackPolicy
    u_min: Tensor
    u_max: Tensor

    def __init__(self, policy: FeedbackPolicy, u_min: Tensor, u_max: Tensor) -> None:
        super().__init__()
        self.policy = policy
        self.register_buffer("u_min", u_min.float())
        self.register_buffer("u_max", u_max.float())

    def forward(self, x: Tensor, x_ref: Tensor, u_ref: Tensor, t: Tensor) -> Tensor:
        return torch.clamp(u_ref + self.policy.mean(x, x_ref, u_ref, t), self.u_min, self.u_max)


def metadata_path(model_path: str | Path) -> Path:
    """Where the metadata of an exported graph lives: next to it, with ``.json`` appended."""
    return Path(str(model_path) + ".json")


def require_exporter() -> None:
    """The ONNX exporter's packages, or an error that says which extra installs them."""
    import importlib

    for name in ("onnx", "onnxscript"):
        try:
            importlib.import_module(name)
        except ImportError:
            raise RuntimeError(
                f"cac export needs {name}, which the deploy extra installs: "
                'pip install "contraction-actor-critic[deploy]" '
                '(in a clone: pip install -e ".[deploy]")'
            ) from None


def export_run(run_dir: str | Path, out: str | Path, fmt: str = "onnx") -> dict[str, Any]:
    """Write ``out`` (the ONNX graph) and ``out.json`` (metadata) for the run's policy."""
    import cac
    from cac.runs import load_policy_network, load_run_config
    from cac.systems import make_system

    if fmt != "onnx":
        raise ValueError(f"unknown export format {fmt!r}; the only one is onnx")
    require_exporter()
    run_dir, out = Path(run_dir), Path(out)
    config = load_run_config(run_dir)
    try:
        policy = load_policy_network(run_dir, config)
    except FileNotFoundError as e:
        raise ValueError(f"{run_dir} has no policy to export ({e})") from None
    if policy is None:
        raise ValueError(
            f"{run_dir} is a {config.algo} run: it has no policy network to export "
            "(its controller solves a Riccati equation every step)"
        )
    system = make_system(config.system)
    model = AppliedControl(policy, system.u_min, system.u_max).eval()
    n, m = system.n, system.m
    example = (torch.zeros(1, n), torch.zeros(1, n), torch.zeros(1, m), torch.zeros(1, 1))
    out.parent.mkdir(parents=True, exist_ok=True)

    batch = torch.export.Dim("batch", min=1)

    # The exporter reports its progress on stdout; keep stdout for the command's output.
    with contextlib.redirect_stdout(sys.stderr):
        program = torch.onnx.export(
            model,
            example,
            input_names=list(INPUTS),
            output_names=["u"],
            dynamic_shapes={name: {0: batch} for name in INPUTS},
            dynamo=True,
            verbose=False,
        )

    if program is None:  # only the legacy exporter (dynamo=False) returns nothing
        raise RuntimeError("the ONNX exporter returned no program")
    atomic_write(out, lambda path: program.save(str(path)))
    state_units, control_units = units_of(system)
    spec = system.spec
    metadata = {
        "format": METADATA_FORMAT,
        "system": system.name,
        "algo": config.algo,
        "seed": config.seed,
        "state": [
            {"name": a, "unit": b} for a, b in zip(spec.state_names, state_units, strict=True)
        ],
        "control": [
            {"name": a, "unit": b} for a, b in zip(spec.control_names, control_units, strict=True)
        ],
        "x_bounds": [list(spec.x_bounds[0]), list(spec.x_bounds[1])],
        "u_bounds": [list(spec.u_bounds[0]), list(spec.u_bounds[1])],
        "wrapped_state": list(spec.wrapped_idx),
        "dt": spec.dt,
        "max_steps": spec.steps,
        "inputs": {"x": n, "x_ref": n, "u_ref": m, "t": 1},
        "t": "k / max_steps, the normalised step index of the reference point",
        "output": "u = clip_U(u_ref + delta_u): the applied control",
        "cac_version": cac.__version__,
        "torch_version": torch.__version__,
    }
    write_json(metadata_path(out), metadata)
    return {"model": str(out), "metadata": str(metadata_path(out)), **metadata}
