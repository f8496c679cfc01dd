"""Training throughput: env-steps/s of the training loop, one seed and S seeds in one process.

For each (preset, algorithm) it builds a group of S trainers of the preset (seeds 0..S-1, in a
temporary directory) for every S asked for, warms each up, then times ``--updates`` updates of
each group in turn, ``--rounds`` times round-robin (this machine is shared and its speed drifts;
round-robin makes the drift touch every S alike). An update is the collection, the algorithm's
preparation (CAC: labelling and the CMG phase) and the PPO update; validation and checkpoints
are off (a run does them every ``eval_every`` updates). It reports the median env-steps/s in
aggregate and per seed, and the median over rounds of the ratio to S = 1.

    OMP_NUM_THREADS=1 python benchmarks/train_speed.py --system car \\
        --presets quick,paper --algos ppo,cac --seeds 1,4,10 \\
        --out benchmarks/results/train_speed.json
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import torch

from cac.algos.loop import SeedGroup, Trainer
from cac.algos.presets import preset_config


def build(system: str, preset: str, algo: str, seeds: int, root: Path) -> SeedGroup:
    overrides = {"total_steps": 10**10, "eval_every": 10**9, "checkpoint_every": 10**9}
    if algo == "cac":
        # The model fit happens once per run; it is not what this measures.
        overrides["cac.dynamics.steps"] = 20
    trainers = [
        Trainer(
            preset_config(algo, system, preset, seed=s, **overrides),
            root / f"{preset}-{algo}-{seeds}" / f"seed{s}",
            progress=False,
            log=lambda _: None,
        )
        for s in range(seeds)
    ]
    return SeedGroup(trainers)


def timed(group: SeedGroup, updates: int) -> float:
    """env-steps/s of the whole group over ``updates`` updates."""
    before = sum(t.state.env_steps for t in group.trainers)
    start = time.perf_counter()
    for _ in range(updates):
        group.step()
    seconds = time.perf_counter() - start
    return (sum(t.state.env_steps for t in group.trainers) - before) / seconds


def measure(
    system: str, preset: str, algo: str, sizes: list[int], updates: int, rounds: int
) -> list[dict]:
    """Rates of every group size, measured round-robin ``rounds`` times so that the machine's
    drifts touch all sizes alike; medians and the median ratio to one seed."""
    with tempfile.TemporaryDirectory() as root:
        groups = {S: build(system, preset, algo, S, Path(root)) for S in sizes}
        try:
            for group in groups.values():
                timed(group, 2)  # warm-up
            rates: dict[int, list[float]] = {S: [] for S in sizes}
            for _ in range(rounds):
                for S, group in groups.items():
                    rates[S].append(timed(group, updates))
        finally:
            for group in groups.values():
                for t in group.trainers:
                    t.close()
    rows = []
    for S in sizes:
        row = {
            "system": system,
            "preset": preset,
            "algo": algo,
            "seeds": S,
            "updates_per_round": updates,
            "rounds": rounds,
            "env_steps_per_s": statistics.median(rates[S]),
            "env_steps_per_s_rounds": rates[S],
            "env_steps_per_s_per_seed": statistics.median(rates[S]) / S,
        }
        if 1 in rates:
            ratios = [r / one for r, one in zip(rates[S], rates[1], strict=True)]
            row["aggregate_vs_one_seed"] = statistics.median(ratios)
        rows.append(row)
    return rows


def minibatch_pass(system: str, sizes: list[int], batch: int, compiled: bool) -> list[dict]:
    """ms of one PPO minibatch's loss, forward and backward (the stacked actor and critic of
    the paper's sizes, S seeds), eager and, with ``compiled``, under ``torch.compile``."""
    from cac.models.policy import Critic, GaussianPolicy, PolicyConfig
    from cac.rl.ppo import ppo_losses
    from cac.rl.stack import LearnerStack
    from cac.systems import make_system

    robot = make_system(system)
    rows = []
    for S in sizes:
        torch.manual_seed(0)
        pairs = [(GaussianPolicy(PolicyConfig(system), robot), Critic(robot)) for _ in range(S)]
        stack = LearnerStack(pairs, (3e-4, 1e-3))
        width = pairs[0][0].encoder.features
        f, a = torch.randn(S, batch, width), torch.randn(S, batch, robot.m)
        old, adv, ret = (torch.randn(S, batch) for _ in range(3))

        def objective(
            f: torch.Tensor,
            a: torch.Tensor,
            old: torch.Tensor,
            adv: torch.Tensor,
            ret: torch.Tensor,
            stack: LearnerStack = stack,
        ) -> torch.Tensor:
            losses = ppo_losses(
                stack.mean(f), stack.log_std(), stack.value(f), a, old, adv, ret, 0.2
            )
            return (losses.policy - 0.01 * losses.entropy + losses.value).sum()

        variants = {"eager": objective}
        if compiled:
            variants["compiled"] = torch.compile(objective)
        first = {}
        for name, fn in variants.items():
            start = time.perf_counter()
            stack.gradients(fn(f, a, old, adv, ret))  # warm-up (and compilation)
            first[name] = time.perf_counter() - start
        # Round-robin, so that the machine's drift touches both variants alike.
        times: dict[str, list[float]] = {name: [] for name in variants}
        for _ in range(7):
            for name, fn in variants.items():
                start = time.perf_counter()
                for _ in range(20):
                    stack.gradients(fn(f, a, old, adv, ret))
                times[name].append((time.perf_counter() - start) / 20 * 1e3)
        for name in variants:
            rows.append(
                {
                    "seeds": S,
                    "batch": batch,
                    "variant": name,
                    "ms": statistics.median(times[name]),
                    "first_call_s": first[name],
                }
            )
            print(
                f"minibatch pass S={S:2d} B={batch} {name:8s}: {rows[-1]['ms']:.2f} ms "
                f"(first call {first[name]:.1f} s)",
                flush=True,
            )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--system", default="car")
    parser.add_argument("--presets", default="quick,paper")
    parser.add_argument("--algos", default="ppo,cac")
    parser.add_argument("--seeds", default="1,4,10", help="group sizes S, comma-separated")
    parser.add_argument("--updates", type=int, default=0, help="updates per round (0: per preset)")
    parser.add_argument("--rounds", type=int, default=5, help="round-robin repetitions")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None, help="append the rows to this JSON")
    parser.add_argument(
        "--minibatch-pass",
        action="store_true",
        help="instead: time one minibatch's loss + backward pass at the paper's minibatch "
        "(256), eager and compiled",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows: list[dict] = []
    if args.minibatch_pass:
        sizes = [int(x) for x in args.seeds.split(",")]
        rows = minibatch_pass(args.system, sizes, 256, compiled=True)
        args.presets = ""
    sizes = [int(x) for x in args.seeds.split(",")]
    for preset in (p for p in args.presets.split(",") if p):
        updates = args.updates or {"quick": 2, "paper": 15, "smoke": 20}[preset]
        for algo in args.algos.split(","):
            for row in measure(args.system, preset, algo, sizes, updates, args.rounds):
                rows.append(row)
                ratio = row.get("aggregate_vs_one_seed")
                print(
                    f"{preset:6s} {algo:4s} S={row['seeds']:2d}: "
                    f"{row['env_steps_per_s']:9.0f} env-steps/s "
                    f"({row['env_steps_per_s_per_seed']:7.0f} per seed"
                    + (f", {ratio:.2f}x one seed)" if ratio else ")"),
                    flush=True,
                )
    if args.out is not None:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        ).stdout.strip()
        machine = {
            "cpu": platform.processor() or platform.machine(),
            "threads": args.threads,
            "torch": torch.__version__,
            "commit": commit,
        }
        previous = json.loads(args.out.read_text()) if args.out.is_file() else []
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps([*previous, {"machine": machine, "rows": rows}], indent=1))


if __name__ == "__main__":
    main()
