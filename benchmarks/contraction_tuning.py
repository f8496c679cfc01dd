"""Choose issue 12's defaults on the validation bank: the same effort for CAC, PPO and the
fixed-metric control (SPEC §13.1–§13.2).

    python benchmarks/contraction_tuning.py --study lr --seeds 3  # stage 1: PPO's update
    python benchmarks/contraction_tuning.py [--systems car,turtlebot] [--seeds 2] [--workers 2]
    python benchmarks/contraction_tuning.py --study geometry  # the quick preset's batch shape
    python benchmarks/contraction_tuning.py --study certificate --seeds 3  # item 4's remedies
    python benchmarks/contraction_tuning.py --study structure --systems car --seeds 3  # item 3
    python benchmarks/contraction_tuning.py --study baselines --seeds 3  # PPO's, fixed metric's
    python benchmarks/contraction_tuning.py --study condition --systems turtlebot --seeds 3
    python benchmarks/contraction_tuning.py --study shape --systems car --seeds 3
    python benchmarks/contraction_tuning.py --study blend --systems turtlebot --seeds 3
    python benchmarks/contraction_tuning.py --study penalty --systems pvtol --seeds 3

Every method gets the same number of configurations, each trained with the ``quick`` preset
and the same seeds through one resumable sweep (``benchmarks/runs/tuning-STUDY/CONFIG/``):
rerun the same command to continue or to add seeds. ``--reuse
benchmarks/runs/contraction`` takes the presets' rows from the 10-seed table's runs of the
same seeds and config. The table ranks configurations by
**validation-bank** MAUC only (``summary.json``'s ``validation_mauc``: the best checkpoint's
score on the validation bank); the test bank is not read, so choosing on this table does not
tune on it. Writes ``benchmarks/results/contraction_tuning.{md,json}``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from cac.eval.metrics import mean_ci95
from cac.experiments.sweep import Job, check_existing, finished_record, plan, run_sweep
from cac.rundir import RunPaths
from cac.runtime import machine_info, write_report

SCALE_FREE = {
    "cac.reward_metric": "normalised",
    "cac.cmg_sampling": "shuffle",
    "cac.cmg_steps": 16,
    "cac.cmg_warmup_steps": 500,
    "cac.ccm.pd_form": "max",
    "cac.ccm.w2_squared": True,
}
"""SPEC §13.1's changes together: a trace-normalised metric in the reward, a CMG trained over the
whole rollout (16 × 1024 states a phase in the quick preset) after a warm-up, the eigenvalue
form of L_PD and a squared ‖C_W2‖."""

LEARNING_RATE: dict[str, tuple[str, dict[str, Any]]] = {
    "ppo-lr3e-4": ("ppo", {"ppo.lr_actor": 3e-4}),
    "ppo-lr1e-3": ("ppo", {"ppo.lr_actor": 1e-3}),
    "ppo-lr2e-3": ("ppo", {"ppo.lr_actor": 2e-3}),
}
"""Stage 1: PPO's three configurations, the actor's learning rate (the first round's tuning
found it the one PPO knob that mattered). The winner's rate is the update every method of
stage 2 uses: CAC and the fixed metric are PPO with another reward, so they share its update."""

SHARED: dict[str, Any] = {}
"""Stage 2's PPO update beyond the preset's. Empty: stage 1 chose ``ppo.lr_actor = 2e-3``,
which the quick preset now holds."""

BEFORE_CERTIFICATE = {
    "cac.actor_certificate": 0.0,
    "cac.actor_certificate_states": 256,
    "cac.ccm.lam": 0.5,
}
"""CAC's actor loss and rate before the certificate study chose the quick preset's (the penalty
off, on 256 states where a configuration turns it on; λ = 0.5 on every system): the studies
that ran before it are pinned to them."""

SQUARED = {"cac.reward_form": "squared"}
DISTANCE = {"cac.reward_form": "distance"}
CONFIGS: dict[str, tuple[str, dict[str, Any]]] = {
    "fixed-s5": ("cac-fixed-metric", {**SHARED, **SQUARED}),
    "fixed-s5-distance": ("cac-fixed-metric", {**SHARED, **DISTANCE}),
    "fixed-s20": ("cac-fixed-metric", {**SHARED, **SQUARED, "cac.metric_scale": 20.0}),
    "cac-s5": ("cac", {**SHARED, **SCALE_FREE, **SQUARED, **BEFORE_CERTIFICATE}),
    "cac-s5-distance": ("cac", {**SHARED, **SCALE_FREE, **DISTANCE, **BEFORE_CERTIFICATE}),
    "cac-s20": (
        "cac",
        {**SHARED, **SCALE_FREE, **SQUARED, "cac.metric_scale": 20.0, **BEFORE_CERTIFICATE},
    ),
}
"""Stage 2: three reward configurations each for the fixed metric and CAC, in pairs: each CAC
configuration has the fixed metric's of the same scale (trace n·s) and form, so a pair's
difference is what learning the metric adds. Three for PPO are stage 1's."""

GEOMETRY: dict[str, tuple[str, dict[str, Any]]] = {
    "ppo-mb4096": ("ppo", {}),
    "ppo-mb1024": ("ppo", {"ppo.minibatch_size": 1024}),
    "ppo-mb512": ("ppo", {"ppo.minibatch_size": 512}),
    "ppo-64x256-mb1024": (
        "ppo",
        {"ppo.num_envs": 64, "ppo.rollout_steps": 256, "ppo.minibatch_size": 1024},
    ),
}
"""Issue 12 item 7: the quick preset's PPO batch geometry (16 384 transitions per update in every
row), chosen on PPO and then checked, before and after, on CAC and the fixed-metric control."""

CERTIFICATE: dict[str, tuple[str, dict[str, Any]]] = {
    "cac": ("cac", BEFORE_CERTIFICATE),
    "cac-actor-cert0.1": ("cac", {**BEFORE_CERTIFICATE, "cac.actor_certificate": 0.1}),
    "cac-actor-cert1": ("cac", {**BEFORE_CERTIFICATE, "cac.actor_certificate": 1.0}),
    "cac-checkpoint-cert0.8": ("cac", {**BEFORE_CERTIFICATE, "cac.checkpoint_certificate": 0.8}),
    "cac-actor-cert0.1-identity": (
        "cac",
        {
            **BEFORE_CERTIFICATE,
            "cac.actor_certificate": 0.1,
            "cac.actor_certificate_metric": "identity",
        },
    ),
    "cac-lam0.1": ("cac", {**BEFORE_CERTIFICATE, "cac.ccm.lam": 0.1}),
    "cac-lam0.1-actor-cert0.1": ("cac", {"cac.ccm.lam": 0.1, "cac.actor_certificate": 0.1}),
    "cac-actor-cert0.1-states64": (
        "cac",
        {
            **BEFORE_CERTIFICATE,
            "cac.actor_certificate": 0.1,
            "cac.actor_certificate_states": 64,
        },
    ),
}
"""Issue 12 item 4: the two remedies for a closed loop that does not contract, each ablated
against CAC as it was (``BEFORE_CERTIFICATE``): a certificate penalty in the actor's loss
at two weights, and certificate-aware checkpoint choice; then the penalty with M = I, the
ablation that removes the learned metric from it; and, for the TurtleBot, whose references move
at 0.06–0.16 m/s, a CMG and certificate at the rate λ = 0.1 instead of 0.5, alone and with the
penalty; last, the penalty on 64 states a step instead of 256, for its cost (the ≤ 2× target).
The table adds each run's certificate on the test bank's visited states
(``benchmarks/contraction.py``'s), as an outcome: the choice is made on validation MAUC alone."""

STRUCTURE: dict[str, tuple[str, dict[str, Any]]] = {
    "cac": ("cac", BEFORE_CERTIFICATE),
    "cac-structured": ("cac", {**BEFORE_CERTIFICATE, "cac.structured_metric": True}),
}
"""Issue 12 item 3: C3M's structured W (C_W2 = 0 by construction for a constant,
coordinate-aligned B: Car, PVTOL, NeuralLander) against the free W, both at CAC's defaults
before the certificate study."""

_BASELINE_KNOBS: dict[str, dict[str, Any]] = {
    "ent0": {"ppo.entropy_coef": 0.0},
    "clip0.1": {"ppo.clip": 0.1},
    "clip0.3": {"ppo.clip": 0.3},
    "gae0.9": {"ppo.gae_lambda": 0.9},
    "std0.1": {"ppo.init_std": 0.1},
    "epochs20": {"ppo.epochs": 20},
    "gamma0.995": {"ppo.gamma": 0.995},
}
BASELINES: dict[str, tuple[str, dict[str, Any]]] = {
    "ppo": ("ppo", {}),
    **{f"ppo-{name}": ("ppo", knob) for name, knob in _BASELINE_KNOBS.items()},
    "fixed": ("cac-fixed-metric", {}),
    "fixed-s1": ("cac-fixed-metric", {"cac.metric_scale": 1.0}),
    "fixed-s25": ("cac-fixed-metric", {"cac.metric_scale": 25.0}),
    **{
        f"fixed-{name}": ("cac-fixed-metric", knob)
        for name, knob in list(_BASELINE_KNOBS.items())[:5]
    },
    "cac": ("cac", {}),
    "cac-gae0.9": ("cac", {"ppo.gae_lambda": 0.9}),
}
"""The baselines' answer to the certificate study's 7 CAC configurations: 7 for PPO and 7 for
the fixed metric, each one change from today's ``quick`` preset (``ppo`` and ``fixed``, whose
runs are the 10-seed table's seeds, copied in). PPO's: the entropy bonus off, the clip range,
GAE's λ, the initial policy std, twice the epochs, a longer horizon. The fixed metric's: its
scale s (the one knob it has of its own) at 1 and 25, and the first five of PPO's. With the
Car's reward form (the distance, 1/(1 + √(s·‖δx‖²))) s = 1 is PPO's reward, and its runs
reproduce PPO's to the bit: the two methods differ in s alone. Then CAC (the 10-seed table's
seeds) against CAC with the change that won for both baselines, GAE's λ = 0.9: whether the
baselines' tuning is a gain of theirs or one any method of the shared PPO core would take."""

CONDITION: dict[str, tuple[str, dict[str, Any]]] = {
    "cac": ("cac", {}),
    "cac-wub1": ("cac", {"cac.ccm.w_ub": 1.0}),
    "cac-wub0.5": ("cac", {"cac.ccm.w_ub": 0.5}),
    "fixed": ("cac-fixed-metric", {}),
    "fixed-cac-shape": ("cac-fixed-metric", {"cac.metric_weights": (7.08, 7.28, 0.64)}),
}
"""The metric's condition number, for the TurtleBot (run with ``--systems turtlebot``). Its
learned M, trace-normalised in the reward, weighs the heading ~10× less than the position
(diagonal ~7, ~7, ~0.7 on visited validation states; condition number ~25), and its policies
track the position better than the fixed metric's but the heading twice as badly, which the
Euclidean MAUC counts in full. W's bounds w_lb·I ≼ W ≼ w_ub·I bound M's condition number by
w_ub / w_lb (w_lb = 0.1; the preset's w_ub = 10 allows 100), which also enters the CCM bound on
the Euclidean tracking error (√(w_ub / w_lb) times the metric's). Today's ``quick`` (its runs
are the 10-seed table's seeds, copied in) against w_ub = 1 and 0.5 (condition number at most 10
and 5). Then the fixed metric (its runs are the 10-seed table's too) against a constant
metric of the learned one's mean shape, diag(7.08, 7.28, 0.64) (``metric_shape_turtlebot.md``,
the 10 CAC seeds, validation states): if that alone loses as CAC does, the loss is the metric's
average anisotropy, not its variation over states or the contraction behind it."""

SHAPE: dict[str, tuple[str, dict[str, Any]]] = {
    "fixed": ("cac-fixed-metric", {}),
    "fixed-cac-shape": ("cac-fixed-metric", {"cac.metric_weights": (7.65, 7.73, 2.20, 2.41)}),
}
"""The condition study's last pair for the Car (run with ``--systems car``): the fixed metric
(its runs are the 10-seed table's, copied in) against a constant metric of the learned one's
mean shape, diag(7.65, 7.73, 2.20, 2.41) (``metric_shape_car.md``, the 10 CAC seeds,
validation states). What it does not reach of CAC's score is the metric's variation over
states and the certificate penalty, not its average weighting of the coordinates."""

BLEND: dict[str, tuple[str, dict[str, Any]]] = {
    "cac": ("cac", {}),
    "cac-blend0.25": ("cac", {"cac.reward_metric_blend": 0.25}),
    "cac-blend0.5": ("cac", {"cac.reward_metric_blend": 0.5}),
    "fixed": ("cac-fixed-metric", {}),
}
"""A remedy for the TurtleBot (run with ``--systems turtlebot``), after the condition study:
its CAC policies track the position better than the fixed metric's but the heading twice as
badly, because the learned metric weighs the heading ~10× less. The reward's metric blended
with the fixed one, (1 − β)·M̄ + β·s·I, puts a floor β·s under every coordinate's weight and
keeps the learned metric's variation and the CMG's training (and certificate) as they are.
β = 0 is today's CAC and the fixed metric is β = 1 without a CMG (their runs are the 10-seed
table's seeds, copied in); β = 0.25 and 0.5 between them."""

PENALTY: dict[str, tuple[str, dict[str, Any]]] = {
    "cac": ("cac", {}),
    "cac-no-penalty": ("cac", {"cac.actor_certificate": 0.0}),
    "cac-actor-cert0.3": ("cac", {"cac.actor_certificate": 0.3}),
    "cac-actor-cert1": ("cac", {"cac.actor_certificate": 1.0}),
    "cac-cmg-steps32": ("cac", {"cac.cmg_steps": 32}),
    "fixed": ("cac-fixed-metric", {}),
}
"""PVTOL's certificate (run with ``--systems pvtol``): today's ``quick`` CAC certifies 63% of
visited test states under the true model, short of issue 12's 90%. Some gain K would certify
84% of them with the same metric, so 21 points are the policy's and 16 the metric's. The
penalty at weight 1 instead of 0.1 presses on the policy's part, 32 CMG steps a phase instead
of 16 on the metric's. Today's CAC, CAC without the penalty and the fixed metric are the
10-seed table's seeds and ``benchmarks/runs/pvtol-no-penalty``'s, copied in. Run with
``--systems quadrotor`` too (its CAC certifies 81%, some gain 99%: the policy's part),
without ``cac-cmg-steps32``, and there the weight 0.3 between 0.1 (84%) and 1 (90%)."""

STUDIES = {
    "penalty": PENALTY,
    "lr": LEARNING_RATE,
    "shape": SHAPE,
    "condition": CONDITION,
    "blend": BLEND,
    "baselines": BASELINES,
    "contraction": CONFIGS,
    "geometry": GEOMETRY,
    "certificate": CERTIFICATE,
    "structure": STRUCTURE,
}
WITH_CERTIFICATES = ("certificate", "structure", "condition", "blend", "penalty")
"""Studies of the certificate itself: their tables add each run's test-bank certificate."""


def _selection(done: list[dict[str, Any]]) -> dict[str, float | None]:
    """How the runs optimised: mean approximate KL and KL-stop rate of their updates, and how
    often the selected checkpoint was the last one validated (still improving at the end)."""
    if not done:
        return {"approx_kl": None, "kl_stopped": None, "best_is_last": None}
    kls, stops, last = [], [], []
    for r in done:
        metrics = pd.read_csv(RunPaths.of(r["out"]).metrics)
        kls.append(metrics["approx_kl"].mean())
        stops.append(metrics["kl_stopped"].mean())
        validated = metrics.dropna(subset=["validation_mauc"])
        last.append(float(r["summary"]["best_iteration"] == int(validated["iteration"].iloc[-1])))
    return {
        "approx_kl": float(np.mean(kls)),
        "kl_stopped": float(np.mean(stops)),
        "best_is_last": float(np.mean(last)),
    }


def _validation_certificate(jobs: list[Job]) -> float | None:
    """Median over seeds of the fraction of 1 024 states visited on the validation bank where
    C_M ≺ 0 under the true model: the certificate a choice may use (the test bank's may not)."""
    from cac.certificates.metric import load_metric
    from cac.certificates.statistics import condition_stats
    from cac.experiments.certify import trajectory_states
    from cac.models.policy import load_policy
    from cac.systems import make_system

    fractions = []
    for job in jobs:
        run = RunPaths.of(job.out)
        if not run.metric.is_file():
            continue
        system, policy = make_system(job.system), load_policy(run.policy)
        states = trajectory_states(system, policy, 1024, job.seed, "validation")
        stats = condition_stats(
            system, load_metric(run.metric), states, policy.mean, job.config().cac.ccm.lam
        )
        fractions.append(stats["C_M_negative_fraction"])
    return float(np.median(fractions)) if fractions else None


def _certificates(done: list[dict[str, Any]], root: Path) -> dict[str, float | None]:
    """Median over seeds of the test-bank certificate fractions (true model) and the mean test
    MAUC: outcomes reported beside the choice, never used for it."""
    from contraction import certificate  # this folder's headline benchmark, same certificate

    jobs = [Job(**{k: r[k] for k in Job.__dataclass_fields__}) for r in done]
    certs = [c["trajectory"]["true"] for c in map(certificate, jobs, [root] * len(jobs)) if c]

    def median(key: str) -> float | None:
        return float(np.median([c[key] for c in certs])) if certs else None

    return {
        "C_M_fraction_validation": _validation_certificate(jobs),
        "C_M_fraction_true": median("C_M_negative_fraction"),
        "C_M_attainable_true": median("C_M_attainable_fraction"),
        "closed_loop_fraction_true": median("closed_loop_contracting_fraction"),
        "test_mauc": float(np.mean([r["summary"]["mauc_mean"] for r in done])) if done else None,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--systems", default="car,turtlebot")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--study", choices=STUDIES, default="contraction")
    parser.add_argument(
        "--also",
        default="",
        help="extra configurations NAME=METHOD:KEY=VALUE;KEY=VALUE (e.g. the winner on CAC)",
    )
    parser.add_argument(
        "--configs", default="", help="train or tabulate only these of the study's (comma list)"
    )
    parser.add_argument("--out", default=None, help="default: benchmarks/runs/tuning-STUDY")
    parser.add_argument("--results", default="benchmarks/results")
    parser.add_argument(
        "--reuse",
        metavar="SWEEP",
        help="copy in that sweep's finished runs of a job's seed and config instead of training "
        "them: the presets' rows (ppo, fixed, cac) from benchmarks/runs/contraction",
    )
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="tabulate the runs that have finished, train nothing (the sweep resumes later)",
    )
    args = parser.parse_args(argv)
    if args.reuse and args.report_only:
        parser.error("--reuse copies runs in before training; --report-only trains nothing")
    systems = [s for s in args.systems.split(",") if s]
    configs = dict(STUDIES[args.study])
    if args.configs:
        wanted = args.configs.split(",")
        unknown = [c for c in wanted if c not in configs]
        if unknown:
            parser.error(
                f"unknown configuration {unknown[0]!r}; the study has: {', '.join(configs)}"
            )
        configs = {name: configs[name] for name in wanted}
    for extra in (e for e in args.also.split(",") if e):
        name, _, spec = extra.partition("=")
        method, _, pairs = spec.partition(":")
        configs[name] = (method, dict(p.split("=", 1) for p in pairs.split(";") if p))
    root = Path(args.out or f"benchmarks/runs/tuning-{args.study}")
    jobs = []
    for name, (method, overrides) in configs.items():
        jobs += plan(systems, [method], range(args.seeds), "quick", root / name, overrides)
    if args.report_only:
        check_existing(jobs)  # never tabulate a run of another config than the one named
        results = [finished_record(job) for job in jobs]
    else:
        results = run_sweep(jobs, root, workers=args.workers, reuse=args.reuse)
    rows = []
    for name, (method, overrides) in configs.items():
        for system in systems:
            done = [
                r
                for r in results
                if r["out"].startswith(str(root / name) + "/")
                and r["system"] == system
                and r["status"] != "failed"
            ]
            scores = np.array([r["summary"]["validation_mauc"] for r in done])
            mean, half = mean_ci95(scores) if scores.size else (None, None)
            outcome = _certificates(done, root / name) if args.study in WITH_CERTIFICATES else {}
            rows.append(
                {
                    "config": name,
                    "method": method,
                    "system": system,
                    "seeds": int(scores.size),
                    "validation_mauc": mean,
                    "ci95": half,
                    "overrides": overrides,
                    "wall_seconds": float(np.mean([r["summary"]["wall_seconds"] for r in done]))
                    if done
                    else None,
                    **_selection(done),
                    **outcome,
                }
            )
    table = [
        "Validation-bank MAUC (mean ± 1.96·s/√n over seeds; lower is better), quick preset.",
        "",
        "| system | config | method | seeds | validation MAUC | wall (s) | mean KL | KL stops "
        "| best = last |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]

    def rank(row: dict[str, Any]) -> tuple[str, str, float]:
        score = row["validation_mauc"]
        return row["system"], row["method"], float("inf") if score is None else score

    if args.study in WITH_CERTIFICATES:
        table[2] += (
            " C_M ≺ 0 (true, validation) | C_M ≺ 0 (true, test) "
            "| some K gives C_M ≺ 0 (true, test) | closed loop contracts (true, test) | test MAUC |"
        )
        table[3] += "---:|---:|---:|---:|---:|"

    def pct(value: float | None) -> str:
        return "–" if value is None else f"{value:.0%}"

    for row in sorted(rows, key=rank):
        ci = f" ± {row['ci95']:.3f}" if row["ci95"] is not None else ""
        score = "–" if row["validation_mauc"] is None else f"{row['validation_mauc']:.3f}{ci}"
        wall = f"{row['wall_seconds']:.0f}" if row["wall_seconds"] is not None else "–"
        kl = "–" if row["approx_kl"] is None else f"{row['approx_kl']:.4f}"
        stops = "–" if row["kl_stopped"] is None else f"{row['kl_stopped']:.0%}"
        last = "–" if row["best_is_last"] is None else f"{row['best_is_last']:.0%}"
        line = (
            f"| {row['system']} | {row['config']} | {row['method']} | {row['seeds']} | "
            f"{score} | {wall} | {kl} | {stops} | {last} |"
        )
        if args.study in WITH_CERTIFICATES:
            test = "–" if row["test_mauc"] is None else f"{row['test_mauc']:.3f}"
            line += (
                f" {pct(row['C_M_fraction_validation'])} | {pct(row['C_M_fraction_true'])} |"
                f" {pct(row['C_M_attainable_true'])} |"
                f" {pct(row['closed_loop_fraction_true'])} | {test} |"
            )
        table.append(line)
    table += [
        "",
        "mean KL: the approximate KL of the policy updates (metrics.csv, mean over updates and",
        "seeds; the target is 0.03); KL stops: the fraction of updates that stopped at it; best =",
        "last: the fraction of seeds whose selected checkpoint is the last validation.",
        "",
        "Configurations:",
        "",
    ]
    for name, (method, overrides) in configs.items():
        table.append(f"- `{name}`: {method}, {json.dumps(overrides) if overrides else 'defaults'}")
    given = sys.argv[1:] if argv is None else argv
    command = " ".join(["python benchmarks/contraction_tuning.py", *given])
    write_report(
        Path(args.results),
        "contraction_tuning" if args.study == "contraction" else f"{args.study}_tuning",
        "Issue 12: configurations chosen on the validation bank"
        + ("" if args.study == "contraction" else f" ({args.study})"),
        table,
        machine_info(command.strip()),
        rows,
    )
    print("\n".join(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
