"""Does a seed trained inside a multi-seed batch train as it does alone (issue 14)?

Trains seeds 0..S-1 together (``cac train --seeds``) and seed K alone, then compares seed K's
two runs: test MAUC, and the largest difference in every column of ``metrics.csv``
(wall-clock aside). Also trains the group a second time to check that the same command gives
the same numbers.

    python benchmarks/seed_batch_parity.py --algos ppo,cac --preset paper \\
        --set total_steps=400000 --set cac.dynamics.steps=300 --seeds 3 --seed 1
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import pandas as pd

from cac.algos.loop import train_seeds
from cac.algos.presets import parse_overrides, preset_config
from cac.runtime import machine_info, write_report


def metrics(path: Path) -> pd.DataFrame:
    """metrics.csv without what says how the seed was trained (wall time, group size)."""
    return pd.read_csv(path / "metrics.csv").drop(columns=["wall_seconds", "seeds_together"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--system", default="car")
    parser.add_argument("--algos", default="ppo,cac")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--seeds", type=int, default=4, help="group size S")
    parser.add_argument("--seed", type=int, default=1, help="the seed K compared")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--results", default="benchmarks/results")
    args = parser.parse_args(argv)
    overrides = parse_overrides(args.set)
    rows, table = (
        [],
        [
            f"Seed {args.seed} trained in a group of {args.seeds} seeds vs alone, "
            f"{args.system}, `{args.preset}` preset, {overrides or 'no overrides'}.",
            "",
            "| method | test MAUC in group | alone | difference | largest metrics.csv difference "
            "(column) | group twice: identical |",
            "|---|---:|---:|---:|---|---|",
        ],
    )
    for algo in args.algos.split(","):
        configs = [
            preset_config(algo, args.system, args.preset, seed=s, **overrides)
            for s in range(args.seeds)
        ]
        with tempfile.TemporaryDirectory() as root:
            base = Path(root)
            quiet = {"progress": False, "log": lambda _: None}
            group = train_seeds(
                configs, [base / "group" / f"seed{s}" for s in range(args.seeds)], **quiet
            )
            again = train_seeds(
                configs, [base / "again" / f"seed{s}" for s in range(args.seeds)], **quiet
            )
            alone = train_seeds([configs[args.seed]], [base / "alone"], **quiet)[0]
            inside = group[args.seed]
            diff = (
                (metrics(base / "group" / f"seed{args.seed}") - metrics(base / "alone")).abs().max()
            )
            column = str(diff.idxmax())
            twice = all(
                a["mauc_mean"] == b["mauc_mean"]
                and metrics(base / "group" / f"seed{s}").equals(
                    metrics(base / "again" / f"seed{s}")
                )
                for s, (a, b) in enumerate(zip(group, again, strict=True))
            )
        row = {
            "algo": algo,
            "mauc_in_group": inside["mauc_mean"],
            "mauc_alone": alone["mauc_mean"],
            "difference": inside["mauc_mean"] - alone["mauc_mean"],
            "largest_metric_difference": float(diff.max()),
            "largest_metric_column": column,
            "group_twice_identical": twice,
        }
        rows.append(row)
        table.append(
            f"| {algo} | {row['mauc_in_group']:.6f} | {row['mauc_alone']:.6f} | "
            f"{row['difference']:.2e} | {row['largest_metric_difference']:.2e} ({column}) | "
            f"{'yes' if twice else 'no'} |"
        )
    given = sys.argv[1:] if argv is None else argv
    command = " ".join(["python benchmarks/seed_batch_parity.py", *given])
    write_report(
        Path(args.results),
        "seed_batch_parity",
        "Issue 14: a seed in a multi-seed batch vs the same seed alone",
        table,
        machine_info(command),
        rows,
    )
    print("\n".join(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
