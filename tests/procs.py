"""Processes seen through Linux's /proc, for the tests of sweeps' worker processes."""

from pathlib import Path


def children_of(pid: int) -> list[int]:
    """The pids of the children of ``pid`` (empty once it has none or is gone)."""
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(c) for c in path.read_text().split()] if path.exists() else []


def workers_of(pid: int) -> list[int]:
    """The children of ``pid`` that are spawned pool workers (not multiprocessing's resource
    tracker, which a spawn context also starts)."""
    return [c for c in children_of(pid) if b"spawn_main" in _cmdline(c)]


def alive(pid: int) -> bool:
    """Whether ``pid`` is running (a zombie has exited)."""
    status = Path(f"/proc/{pid}/status")
    try:
        return "State:\tZ" not in status.read_text()
    except OSError:
        return False


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""
