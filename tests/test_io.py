import argparse
import json
import os
import stat
import tempfile

import numpy as np
import pandas as pd
import pytest

import cac.io
from cac.io import CsvLog, atomic_write, current_umask, write_json, write_text
from cac.runtime import labelled_path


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


def test_csv_log_appends_and_writes_what_one_write_of_all_rows_would(tmp_path):
    """Rows appended one by one, a column that appears late, and a fresh log over a longer
    file (a resumed run's) all end in pandas' bytes for the same rows."""
    rows = [
        {"iteration": 1, "loss": 0.1 + 0.2, "kl": 1e-05},
        {"iteration": 2, "loss": -3.0, "kl": float("nan")},
        {"iteration": 3, "loss": 2.5, "kl": 0.5, "validation": 1.25},
        {"iteration": 4, "loss": 1e20, "kl": np.float32(0.25)},
    ]
    path = tmp_path / "metrics.csv"
    log = CsvLog(path)
    for i in range(1, len(rows) + 1):
        log.write(rows[:i])
        expected = pd.DataFrame(rows[:i]).to_csv(index=False)
        assert path.read_text() == expected
    resumed = CsvLog(path)  # a new process resuming from the checkpoint of update 2
    resumed.write([*rows[:2], {"iteration": 3, "loss": 7.0, "kl": 0.0}])
    assert pd.read_csv(path)["loss"].tolist() == [0.30000000000000004, -3.0, 7.0]


def test_csv_log_appends_instead_of_rewriting(tmp_path, monkeypatch):
    """Once the header holds every column, a row costs one appended line, not a rewrite."""
    path = tmp_path / "metrics.csv"
    log = CsvLog(path)
    rows = [{"iteration": 1, "loss": 0.5}]
    log.write(rows)
    rewrites = []
    monkeypatch.setattr(cac.io, "write_text", lambda *a: rewrites.append(a))
    for i in range(2, 50):
        rows.append({"iteration": i, "loss": 1.0 / i})
        log.write(rows)
    assert not rewrites
    assert pd.read_csv(path)["iteration"].tolist() == list(range(1, 50))


def test_atomic_write_reaches_the_disk_before_the_rename(tmp_path, monkeypatch):
    """The new file is synced before it replaces the old one, then the directory after."""
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", stat.S_ISDIR(os.fstat(fd).st_mode)))
        real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", None))
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    write_text(tmp_path / "a.txt", "new")
    assert events == [("fsync", False), ("replace", None), ("fsync", True)]
    assert (tmp_path / "a.txt").read_text() == "new"


def test_labelled_path_splits_at_the_last_equals_sign(tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    assert labelled_path(f"CAC={runs}") == ("CAC", runs)
    assert labelled_path(f"β=0.5={runs}") == ("β=0.5", runs)
    for bad in (str(runs), f"={runs}", "CAC="):
        with pytest.raises(argparse.ArgumentTypeError, match="LABEL=DIR"):
            labelled_path(bad)
    with pytest.raises(argparse.ArgumentTypeError, match="is not a folder"):
        labelled_path(f"CAC={tmp_path / 'lam=0.3'}")


def test_cached_cells_compute_what_is_missing_or_stale_and_resume(tmp_path, capsys):
    from cac.runtime import cached_cells

    cache, calls = tmp_path / "cells.json", []

    def compute(key):
        calls.append(key)
        return {"value": len(calls)}

    data = cached_cells(cache, ["a", "b"], compute, "cmd")
    assert data["cells"] == {"a": {"value": 1}, "b": {"value": 2}}
    assert data["machine"]["command"] == "cmd"
    assert json.loads(cache.read_text())["cells"] == data["cells"]
    # A second run computes only the new key, and recomputes what is stale.
    data = cached_cells(cache, ["a", "b", "c"], compute, "cmd", stale=lambda c: c["value"] == 2)
    assert calls == ["a", "b", "b", "c"]
    assert data["cells"] == {"a": {"value": 1}, "b": {"value": 3}, "c": {"value": 4}}
    assert "c {" in capsys.readouterr().out


def test_report_helpers_write_lines_then_machine_and_share_the_run_arguments(tmp_path, capsys):
    from cac.runtime import SYSTEMS, publish, run_table_parser, write_report

    text = publish(tmp_path / "r.md", ["# T", "", "| a |"], {"cpu": "x", "torch": "2"})
    assert text == "# T\n\n| a |\n\n- cpu: x\n- torch: 2\n"
    assert (tmp_path / "r.md").read_text() == text
    assert capsys.readouterr().out == text
    # write_report's Markdown is the same text, its title made the first line.
    assert write_report(tmp_path, "w", "T", ["| a |"], {"cpu": "x", "torch": "2"}, []) == text

    parser = run_table_parser("First.\n\nRest.", methods=("cac", "ppo"), seeds=3, runs="R", out="O")
    assert parser.description == "First."
    args = parser.parse_args([])
    assert (args.systems, args.algos, args.seeds, args.runs, args.out) == (
        SYSTEMS,
        "cac,ppo",
        3,
        "R",
        "O",
    )
    assert not args.report_only and parser.parse_args(["--report-only"]).report_only


def test_regenerating_a_report_keeps_its_hand_written_notes(tmp_path):
    from cac.runtime import NOTES_MARKER, publish, write_markdown

    path = tmp_path / "r.md"
    publish(path, ["# T", "", "| 1 |"], {"command": "a"})
    path.write_text(path.read_text() + f"\n{NOTES_MARKER}\n\n## Reading\n\nIt says 1.\n")
    notes = f"{NOTES_MARKER}\n\n## Reading\n\nIt says 1.\n"
    publish(path, ["# T", "", "| 2 |"], {"command": "b"})
    assert path.read_text() == "# T\n\n| 2 |\n\n- command: b\n\n" + notes
    # Regenerating twice changes nothing more; a file without the marker is replaced whole.
    publish(path, ["# T", "", "| 2 |"], {"command": "b"})
    assert path.read_text() == "# T\n\n| 2 |\n\n- command: b\n\n" + notes
    bare = tmp_path / "bare.md"
    bare.write_text("old text\n")
    assert write_markdown(bare, "new\n") == "new\n" and bare.read_text() == "new\n"
    with pytest.raises(ValueError, match="notes marker"):
        write_markdown(bare, f"table\n{NOTES_MARKER}\n")


def test_write_report_keeps_notes_from_the_first_marker_even_with_spaces(tmp_path):
    from cac.runtime import NOTES_MARKER, write_report

    write_report(tmp_path, "r", "T", ["| 1 |"], {"command": "a"}, [])
    path = tmp_path / "r.md"
    notes = f"  {NOTES_MARKER} \n\nIt says 1.\n{NOTES_MARKER}\nMore.\n"
    path.write_text(path.read_text() + "\n" + notes)
    text = write_report(tmp_path, "r", "T", ["| 2 |"], {"command": "b"}, [])
    assert text == "# T\n\n| 2 |\n\n- command: b\n"
    assert path.read_text() == text + "\n" + notes
