"""Issue 12's robustness check: CAC, PPO and the fixed metric under disturbance, model mismatch
and delay, and the TurtleBot sim-to-real protocol, on the runs of ``benchmarks/contraction.py``.

    python benchmarks/robustness_study.py [--runs benchmarks/runs/contraction] [--seeds 3] \
        [--systems car,turtlebot,pvtol]

Evaluates only (nothing is trained): each study is one ``cac robustness`` over seeds 0 … S−1 of
every method, written to ``benchmarks/results/robustness-v2/SYSTEM-STUDY/``, and one
``cac sim2real`` to ``benchmarks/results/robustness-v2/sim2real/``. A study whose runs are not
all finished is skipped and named. A study written before is replaced (``--force``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cac.cli import main as cac
from cac.experiments.sweep import job_dir

METHODS = ("cac", "ppo", "cac-fixed-metric")
STUDIES = {
    ("car", "disturbance"): "0,0.5,1,2",
    ("turtlebot", "disturbance"): "0,0.05,0.1,0.2",
    ("turtlebot", "delay"): "0,1,2,3",
    ("turtlebot", "command_delay"): "0,1,2,3",
    ("turtlebot", "param:c1"): "0.8,0.9,1,1.1,1.2",
    ("pvtol", "disturbance"): "0,0.5,1,2",
    ("pvtol", "param:mass"): "0.8,0.9,1,1.1,1.2",
    ("neurallander", "param:mass"): "0.8,0.9,1,1.1,1.2",
    ("quadrotor", "disturbance"): "0,0.5,1,2",
    ("quadrotor", "param:gravity"): "0.9,0.95,1,1.05,1.1",
}
"""(system, what varies) → levels; ``param:NAME`` scales a physical constant (model mismatch)."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--runs", type=Path, default=Path("benchmarks/runs/contraction"), help="a sweep's root"
    )
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/robustness-v2"))
    parser.add_argument(
        "--systems", default="", help="only these systems' studies (comma list; default: all)"
    )
    args = parser.parse_args(argv)
    wanted = {s for s in args.systems.split(",") if s} or {s for s, _ in STUDIES}

    def runs(system: str) -> list[str] | None:
        dirs = [job_dir(args.runs, system, m, s) for m in METHODS for s in range(args.seeds)]
        missing = [d for d in dirs if not (d / "summary.json").is_file()]
        if missing:
            print(f"skipped {system}: {len(missing)} runs unfinished, e.g. {missing[0]}")
            return None
        return [str(d) for d in dirs]

    status = 0
    for (system, vary), levels in STUDIES.items():
        if system not in wanted:
            continue
        found = runs(system)
        if found is None:
            continue
        name = f"{system}-{vary.replace('param:', '')}"
        argv_ = ["robustness", *found, "--vary", vary, "--levels", levels]
        status |= cac([*argv_, "--out", str(args.out / name), "--force"])
    found = runs("turtlebot") if "turtlebot" in wanted else None
    if found is not None:
        status |= cac(["sim2real", *found, "--out", str(args.out / "sim2real"), "--force"])
    return status


if __name__ == "__main__":
    sys.exit(main())
