"""Deployment: run an exported controller with onnxruntime (``pip install ".[deploy]"``).

from cac.deploy import load
controller = load("car-cac.onnx")        # reads car-cac.onnx.json too
u = controller.control(x, x_ref, u_ref, t)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from cac.deploy.export import INPUTS, METADATA_FORMAT, metadata_path


class OnnxController:
    """An exported controller: ``control(x, x_ref, u_ref, t) -> u`` for one state or a batch."""

    def __init__(self, path: str | Path, system: str | None = None) -> None:
        try:
            import onnxruntime as ort
        except ImportError:
            raise RuntimeError(
                'cac.deploy needs onnxruntime: pip install "contraction-actor-critic[deploy]" '
                '(in a clone: pip install -e ".[deploy]")'
            ) from None
        self.path = path = Path(path)
        meta_path = metadata_path(path)
        if not path.is_file() or not meta_path.is_file():
            raise FileNotFoundError(f"need {path} and its metadata {meta_path}")
        self.metadata: dict[str, Any] = json.loads(meta_path.read_text())
        if self.metadata.get("format") != METADATA_FORMAT:
            raise ValueError(f"{meta_path}: not cac controller metadata")
        if system is not None and system != self.metadata["system"]:
            raise ValueError(f"{path} controls {self.metadata['system']!r}, not {system!r}")
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.sizes = self.metadata["inputs"]
        # A controller that ignores an input (C3M ignores t) has it pruned from the graph.
        self.graph_inputs = {i.name for i in self.session.get_inputs()}
        self.u_min, self.u_max = (
            np.asarray(b, dtype=np.float32) for b in self.metadata["u_bounds"]
        )

    def control(self, x: ArrayLike, x_ref: ArrayLike, u_ref: ArrayLike, t: ArrayLike) -> np.ndarray:
        """Applied control u: (m,) for one state, (B, m) for a batch; clamped to U.

        Raises ValueError for an input that is not finite (NaN, ±inf, or beyond float32) and
        RuntimeError if the graph's output is not, so that no NaN ever reaches an actuator.
        """
        arrays: dict[str, np.ndarray] = {}
        single = np.ndim(x) == 1
        for name, value in zip(INPUTS, (x, x_ref, u_ref, t), strict=True):
            a = np.asarray(value, dtype=np.float32)
            if name == "t" and a.ndim == (0 if single else 1):
                a = a.reshape(() if single else (-1,))[..., None]
            a = a[None] if single else a
            if a.ndim != 2 or a.shape[1] != self.sizes[name]:
                raise ValueError(
                    f"{name} must have {self.sizes[name]} entries per state "
                    f"({self.metadata['system']}), got shape {np.shape(value)}"
                )
            # Checked after the float32 cast: a finite float64 beyond its range becomes inf.
            if not np.isfinite(a).all():
                raise ValueError(f"{name} is not finite: {_first_non_finite(a, single)}")
            arrays[name] = a
        batch = {a.shape[0] for a in arrays.values()}
        if len(batch) != 1:
            raise ValueError(f"inputs disagree on the batch size: {sorted(batch)}")
        feed = {name: a for name, a in arrays.items() if name in self.graph_inputs}
        u = np.asarray(self.session.run(None, feed)[0])
        # Before the clamp: np.clip keeps NaN and would turn ±inf into a full-scale command.
        if not np.isfinite(u).all():
            raise RuntimeError(
                f"the controller's output is not finite ({self.path} may be corrupt): "
                f"{_first_non_finite(u, single)}"
            )
        u = np.clip(u, self.u_min, self.u_max)
        return u[0] if single else u


def _first_non_finite(a: np.ndarray, single: bool) -> str:
    """The first row of the (B, k) array ``a`` holding a non-finite entry, for an error message."""
    rows = np.flatnonzero(~np.isfinite(a).all(axis=1))
    values = "[" + ", ".join(f"{v:.6g}" for v in a[rows[0]].tolist()) + "]"
    return values if single else f"{values} in state(s) {rows[:8].tolist()}"


def load(path: str | Path, system: str | None = None) -> OnnxController:
    """The exported controller at ``path`` (``system``, if given, must match its metadata)."""
    return OnnxController(path, system)
