"""Compare same-named run directories of two trees: test MAUC, summary figures, metrics.csv.

    python benchmarks/compare_runs.py BEFORE_DIR AFTER_DIR

Each subdirectory of BEFORE_DIR that is a run is matched with the one of the same name in
AFTER_DIR. Timing columns (wall_seconds) are left out; everything else must be equal exactly.
Prints a Markdown table; exits 1 if any pair differs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pandas as pd

FIGURES = (
    "mauc_mean",
    "mauc_ci95",
    "env_steps",
    "terminated_fraction",
    "riccati_fallbacks",
    "best_iteration",
    "validation_mauc",
)


def compare(before: Path, after: Path) -> tuple[list[str], bool]:
    lines = [
        "| run | test MAUC | summary.json | metrics.csv |",
        "|---|---:|---|---|",
    ]
    same_everywhere = True
    for run in sorted(p for p in before.iterdir() if (p / "summary.json").is_file()):
        other = after / run.name
        if not (other / "summary.json").is_file():
            lines.append(f"| {run.name} | – | missing after | – |")
            same_everywhere = False
            continue
        a = json.loads((run / "summary.json").read_text())
        b = json.loads((other / "summary.json").read_text())
        differing = [k for k in FIGURES if k in a and a[k] != b.get(k)]
        metrics = "n/a (no updates)"
        if (run / "metrics.csv").is_file():
            ma = pd.read_csv(run / "metrics.csv").drop(columns=["wall_seconds"])
            mb = pd.read_csv(other / "metrics.csv").drop(columns=["wall_seconds"])
            metrics = "identical" if ma.equals(mb) else "DIFFERENT"
        same = not differing and metrics != "DIFFERENT"
        same_everywhere &= same
        summary = "identical" if not differing else f"DIFFERENT: {', '.join(differing)}"
        lines.append(f"| {run.name} | {a['mauc_mean']:.6g} | {summary} | {metrics} |")
    return lines, same_everywhere


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before", type=Path, help="a folder of run directories")
    parser.add_argument("after", type=Path, help="a folder with runs of the same names")
    args = parser.parse_args(argv)
    for folder in (args.before, args.after):
        if not folder.is_dir():
            parser.error(f"{folder} is not a folder")
    table, same = compare(args.before, args.after)
    print("\n".join(table))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
