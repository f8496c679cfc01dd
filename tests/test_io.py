import os
import stat
import tempfile

import pytest

import cac.io
from cac.io import atomic_write, current_umask, write_json, write_text


@pytest.fixture
def umask():
    """Set the process umask for one test and put the previous one back afterwards."""
    previous = os.umask(0o022)
    yield os.umask
    os.umask(previous)


def _mode(path):
    return stat.S_IMODE(path.stat().st_mode)


@pytest.mark.parametrize(("mask", "mode"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_written_files_honour_the_umask(tmp_path, umask, mask, mode):
    umask(mask)
    assert current_umask() == mask
    assert _mode(write_text(tmp_path / "report.md", "hello\n")) == mode
    assert _mode(write_json(tmp_path / "run" / "metrics.json", {"mauc": 1.0})) == mode
    out = atomic_write(tmp_path / "model.onnx", lambda p: p.write_bytes(b"\0"))
    assert _mode(out) == mode
    assert _mode(atomic_write(tmp_path / "policy.pt", _save_through_a_private_file)) == mode
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def _save_through_a_private_file(path):
    """A writer that saves atomically itself: its file replaces the temporary one, mode 0o600."""
    fd, own = tempfile.mkstemp(dir=path.parent)
    os.close(fd)
    os.replace(own, path)


@pytest.mark.parametrize("status", ["missing", "Name:\tpython\n"])
def test_umask_without_proc_falls_back_and_keeps_the_mask(tmp_path, umask, monkeypatch, status):
    proc = tmp_path / "status"
    if status != "missing":
        proc.write_text(status)
    monkeypatch.setattr(cac.io, "_PROC_STATUS", proc)
    umask(0o027)
    assert current_umask() == 0o027
    assert _mode(write_text(tmp_path / "a.txt", "a")) == 0o640
    assert umask(0o022) == 0o027  # the fallback put the mask back
