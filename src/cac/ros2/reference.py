"""Reference trajectories as files (NPZ or CSV) for deployment: x*ₖ, u*ₖ on the grid k·dt."""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cac.io import atomic_write


@dataclass(frozen=True)
class ReferenceFile:
    system: str
    dt: float
    x: np.ndarray
    """x*: (L + 1, n)."""
    u: np.ndarray
    """u*: (L, m)."""

    @property
    def steps(self) -> int:
        return self.u.shape[0]


def save_reference(path: str | Path, ref: ReferenceFile) -> Path:
    """Write ``ref`` as NPZ (``.npz``) or CSV (any other suffix; a header line holds system, dt)."""
    path = Path(path)
    if path.suffix == ".npz":

        def write(p: Path) -> None:
            buffer = io.BytesIO()
            np.savez(buffer, system=ref.system, dt=ref.dt, x=ref.x, u=ref.u)
            p.write_bytes(buffer.getvalue())

        return atomic_write(path, write)
    n, m = ref.x.shape[1], ref.u.shape[1]
    u = np.vstack([ref.u, ref.u[-1:]])  # the last row repeats u* so that every row is complete
    table = np.hstack([np.arange(ref.steps + 1)[:, None], ref.x, u])
    header = f"# system={ref.system} dt={ref.dt}\nk," + ",".join(
        [f"x{i}" for i in range(n)] + [f"u{j}" for j in range(m)]
    )
    lines = [header] + [",".join(f"{v:.9g}" for v in row) for row in table]
    return atomic_write(path, lambda p: p.write_text("\n".join(lines) + "\n"))


def load_reference(path: str | Path) -> ReferenceFile:
    """A reference written by :func:`save_reference`, with clear errors for other files."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no reference file at {path}")
    try:
        if path.suffix == ".npz":
            data = np.load(path, allow_pickle=False)
            return ReferenceFile(str(data["system"]), float(data["dt"]), data["x"], data["u"])
        first, header, *rows = path.read_text().splitlines()
        meta = dict(item.split("=") for item in first.lstrip("# ").split())
        columns = header.split(",")
        n = sum(c.startswith("x") for c in columns)
        table = np.array([[float(v) for v in r.split(",")] for r in rows])
        return ReferenceFile(
            meta["system"], float(meta["dt"]), table[:, 1 : 1 + n], table[:-1, 1 + n :]
        )
    except (KeyError, ValueError, IndexError) as e:
        raise ValueError(f"{path}: not a cac reference file ({e})") from None
