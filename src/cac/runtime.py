"""Process-level settings shared by benchmarks, timing and workers."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch


@contextmanager
def num_threads(count: int = 1) -> Iterator[None]:
    """Run the block with ``count`` intra-op threads, restoring the previous setting after."""
    previous = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def cpu_description() -> str:
    """The CPU's model and the vector instructions torch's kernels use, e.g. ``AMD EPYC
    (AVX2)``. Runs reproduce bit for bit on one kind of CPU; on another the kernels' rounding
    differs and a run of the same seed drifts to other numbers."""
    import platform

    model = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text(errors="replace").splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return f"{model} ({torch.backends.cpu.get_cpu_capability()})"


def machine_info(command: str) -> dict[str, object]:
    """Where and how a benchmark ran: platform, cores, versions, date and the command."""
    import os
    import platform
    from datetime import datetime, timezone

    from cac import __version__

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu": cpu_description(),
        "cpus": os.cpu_count(),
        "torch threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "cac": __version__,
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": command,
    }


def labelled_path(spec: str) -> tuple[str, Path]:
    """``LABEL=DIR`` as ``(LABEL, Path(DIR))``, an argparse ``type`` for benchmarks that compare
    named run folders. The last ``=`` splits, so a label may hold one (``β=0.5=runs/blend``);
    DIR must be an existing folder, which also catches a folder name with ``=`` in it."""
    label, sep, folder = spec.rpartition("=")
    if not sep or not label or not folder:
        raise argparse.ArgumentTypeError(f"takes LABEL=DIR, got {spec!r}")
    if not Path(folder).is_dir():
        raise argparse.ArgumentTypeError(f"{folder!r} (from {spec!r}) is not a folder")
    return label, Path(folder)


SYSTEMS = "car,pvtol,neurallander,quadrotor,turtlebot"
"""The five paper-and-TurtleBot systems, the default ``--systems`` of the run benchmarks."""


def run_table_parser(
    doc: str | None, *, methods: Iterable[str], seeds: int, runs: str, out: str
) -> argparse.ArgumentParser:
    """The arguments every benchmark that tabulates finished runs shares: ``--systems``,
    ``--algos``, ``--seeds`` (seeds 0 … S − 1), ``--runs`` (a sweep's root, ``runs/SYSTEM/
    ALGO/seedS`` under it), ``--out`` (the report's path without suffix) and
    ``--report-only`` (tabulate the cells already cached, compute none). The description is
    ``doc``'s first paragraph; a benchmark adds its own arguments to the parser returned."""
    parser = argparse.ArgumentParser(description=(doc or "").split("\n\n")[0])
    parser.add_argument("--systems", default=SYSTEMS)
    parser.add_argument("--algos", default=",".join(methods))
    parser.add_argument("--seeds", type=int, default=seeds)
    parser.add_argument("--runs", default=runs)
    parser.add_argument("--out", default=out)
    parser.add_argument("--report-only", action="store_true")
    return parser


def markdown(lines: Iterable[str], machine: dict[str, Any]) -> str:
    """A report's Markdown: ``lines``, a blank line, then the machine as ``- key: value``."""
    return "\n".join([*lines, "", *(f"- {k}: {v}" for k, v in machine.items())]) + "\n"


NOTES_MARKER = "<!-- Written by hand from here on; regenerating the report above keeps it. -->"
"""The line in a generated report after which its text is a person's (a reading of the
table), which :func:`write_markdown` carries over when it writes the report again."""


def write_markdown(path: Path, text: str) -> str:
    """Write the generated report ``text`` to ``path``, keeping the hand-written notes of the
    file already there: its lines from the first :data:`NOTES_MARKER` on (the marker's line
    may carry spaces around it). Returns what was written."""
    from cac.io import write_text

    if NOTES_MARKER in text:
        raise ValueError(f"a generated report may not contain the notes marker {NOTES_MARKER!r}")
    if path.is_file():
        old = path.read_text(encoding="utf-8").splitlines(keepends=True)
        notes = [i for i, line in enumerate(old) if line.strip() == NOTES_MARKER]
        if notes:
            text = text + "\n" + "".join(old[notes[0] :])
    write_text(path, text)
    return text


def publish(path: Path, lines: Iterable[str], machine: dict[str, Any]) -> str:
    """Write :func:`markdown` of ``lines`` and ``machine`` to ``path`` (its notes kept,
    :func:`write_markdown`), print the generated part and return it."""
    text = markdown(lines, machine)
    write_markdown(path, text)
    print(text, end="")
    return text


def write_report(
    out: Path, stem: str, title: str, table: list[str], machine: dict, rows: list
) -> str:
    """Write ``stem``.md (title, Markdown table, machine; its notes kept,
    :func:`write_markdown`) and ``stem``.json under ``out``. Returns the generated Markdown."""
    from cac.io import write_json

    text = markdown([f"# {title}", "", *table], machine)
    out.mkdir(parents=True, exist_ok=True)
    write_markdown(out / f"{stem}.md", text)
    write_json(out / f"{stem}.json", {"machine": machine, "results": rows})
    return text


def cached_cells(
    cache: Path,
    keys: Iterable[str],
    compute: Callable[[str], dict[str, Any]],
    command: str,
    stale: Callable[[dict[str, Any]], bool] = lambda cell: False,
) -> dict[str, Any]:
    """A benchmark's results per cell, kept in the JSON file ``cache``: each key not there yet
    (or whose cell is ``stale``) is computed, printed and saved at once, with the machine and
    ``command``, so an interrupted benchmark resumes where it stopped. Returns every cell."""
    import json

    from cac.io import write_json

    data = json.loads(cache.read_text()) if cache.is_file() else {"cells": {}}
    cells: dict[str, Any] = data["cells"]
    for key in keys:
        if key in cells and not stale(cells[key]):
            continue
        cells[key] = compute(key)
        print(key, json.dumps(cells[key]), flush=True)
        data["machine"] = machine_info(command)
        write_json(cache, data)
    return data
