"""Can the loop the plant runs be certified at all on the NeuralLander? A true-model oracle's.

    python benchmarks/oracle_certificate.py [--steps 1000,4000] [--gains '25,10;4,4']
        [--conditions 'nominal;U × 100'] [--report-only]

Issue 12's certificate, asked of the loop the plant runs (u clipped to U, no gain on a
saturated input), is not reached on the NeuralLander by any trained policy
(``applied_certificate.md``). Is that the policies' doing or the task's? This asks it of a
controller that knows the true model: the oracle of ``tracking_floor.py``, δu = −(F_a(x) −
F_a(x*))/m − k_p δp − k_d δv, whose smooth loop is exactly the linear δp̈ = −k_p δp − k_d δv
(contracting at every rate below the slowest pole, up to 2–10 /s for the gains of the grid),
and which tracks at the task's floor (test MAUC 1.655 at k_p, k_d = 25, 10).

For each gain of the grid, on the nominal task, with U's half-widths × 100 (the inputs no longer
saturate), with X's velocity bounds × 2 (the clip to X, which the certificate leaves out and the
realised rate counts, no longer holds the robot), and with both (the references kept), on the
test bank: the MAUC (mean ± 95% CI clustered by
reference), the share of the 1 024 visited states (seed 0) where some input saturates, and
C_M ≺ 0 at the preset's λ = 0.5 on the smooth and on the applied loop for a fresh metric fitted
under the true model to the oracle's *applied* loop (``--steps`` Adam steps on 8 192 visited
validation-bank states, as ``cac certify --fit-loop applied`` and ``applied_certificate.py``
fit the trained policies; each length a cell of its own), the metric's W span (max λ_max(W) ÷
min λ_min(W) over those states), and the contraction the loop realises over 100 whole
test-bank episodes (``realised_contraction``: the simulator's step linearised along each, both
clips included; median rate and the share of episodes at λ or faster, Euclidean and in the
fitted metric). With U widened the two loops coincide and the fit must certify nearly
everything: that row checks the fit. A pointwise fraction only bounds the realised rate: a
metric that grows along the flow can show C_M ≺ 0 at a state without the loop contracting.
Cells are cached in the JSON (an interrupted run resumes); writes
``benchmarks/results/oracle_certificate.{md,json}``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, cast

import torch
from torch import Tensor

from cac.certificates.fit import MetricFitConfig, fresh_metric
from cac.certificates.statistics import condition_stats, realised_contraction
from cac.eval.banks import make_bank
from cac.eval.metrics import clustered_mean_ci95
from cac.experiments.certify import (
    FIT_STATES,
    episode_trajectories,
    fit_to_controller,
    trajectory_states,
)
from cac.runtime import cached_cells, publish
from cac.sim.tracking import Observation
from cac.systems.neural_lander import NeuralLander
from tracking_floor import CONDITIONS, GAINS, Oracle, relaxed, scores

LAM = 0.5
"""The NeuralLander's contraction rate in every preset (``cac.ccm.lam``)."""
TEST_STATES = 1024
EPISODES = 100
"""Whole test-bank episodes, one per reference, whose realised contraction is measured."""


class OracleFeedback:
    """The oracle as a feedback law δu(x, x*, u*, t), the form the certificate tools take."""

    def __init__(self, oracle: Oracle) -> None:
        self.oracle = oracle

    def mean(self, x: Tensor, x_ref: Tensor, u_ref: Tensor, t: Tensor) -> Tensor:
        """δu: (N, 3) for x, x*: (N, 6)."""
        return self.oracle(Observation(x, x_ref, u_ref, t))

    def eval(self) -> OracleFeedback:
        """Nothing to switch (the evaluation controller calls it on a policy)."""
        return self


def cell(
    label: str, u_factor: float, x_factor: float, kp: float, kd: float, steps: int
) -> dict[str, Any]:
    """One oracle's figures (see the module docstring)."""
    system = cast(NeuralLander, relaxed("neurallander", u_factor, x_factor))
    oracle = Oracle(system, kp, kd)
    feedback = OracleFeedback(oracle)
    test = make_bank(system, "test")
    result = scores(system, oracle, test)
    states = trajectory_states(system, feedback, TEST_STATES, 0)  # type: ignore[arg-type]
    cmg = fresh_metric(system, 0)
    fit = fit_to_controller(
        system,
        system,
        cmg,
        feedback,  # type: ignore[arg-type]
        LAM,
        MetricFitConfig(steps=steps, loop="applied"),
        FIT_STATES,
        0,
    )
    stats = condition_stats(system, cmg, states, feedback.mean, LAM)
    trajectory, taken = episode_trajectories(system, feedback, EPISODES)  # type: ignore[arg-type]
    realised = realised_contraction(
        system, cmg, trajectory, taken, feedback.mean, system.spec.dt, LAM
    )
    return {
        "condition": label,
        "gains": [kp, kd],
        "steps": steps,
        "test_mauc": clustered_mean_ci95(result["mauc"], test.ref_index),
        "saturated": stats["saturated_fraction"],
        "fit_fraction_after": fit.fraction_after,
        "smooth": stats["C_M_negative_fraction"],
        "applied": stats["C_M_applied_negative_fraction"],
        "W_span": stats["W_span"],
        "realised": realised,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", default="1000", help="fit lengths, comma-separated")
    parser.add_argument("--gains", default=";".join(f"{kp:g},{kd:g}" for kp, kd in GAINS))
    parser.add_argument("--conditions", default=";".join(c[0] for c in CONDITIONS))
    parser.add_argument("--out", default="benchmarks/results/oracle_certificate")
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    factors = {label: (u, x) for label, u, x in CONDITIONS}
    unknown = set(args.conditions.split(";")) - set(factors)
    if unknown:
        parser.error(f"--conditions: unknown {sorted(unknown)}; known: {sorted(factors)}")
    asked = [
        f"{label}|{','.join(f'{float(g):g}' for g in gains.split(','))}|{int(steps)}"
        for label in args.conditions.split(";")
        for gains in args.gains.split(";")
        for steps in args.steps.split(",")
    ]
    command = " ".join(["python", *(a for a in sys.argv if a != "--report-only")])

    def compute(key: str) -> dict[str, Any]:
        label, gains, steps = key.split("|")
        kp, kd = (float(g) for g in gains.split(","))
        return {**cell(label, *factors[label], kp, kd, int(steps)), "command": command}

    data = cached_cells(
        out.with_suffix(".json"), [] if args.report_only else asked, compute, command
    )
    order = {label: i for i, (label, _, _) in enumerate(CONDITIONS)}
    cells = sorted(
        data["cells"].values(),
        key=lambda c: (order[c["condition"]], c["gains"], c["steps"]),
    )
    commands = sorted({c["command"] for c in cells})

    def rate(c: dict[str, Any], name: str) -> str:
        r = c["realised"][name]
        return f"{r['rate_median']:+.2f} ({r['fraction_at_lam']:.0%} at λ)"

    lines = [
        "# Issue 12: can the NeuralLander's applied loop be certified? A true-model oracle's",
        "",
        "Commands that computed these cells: "
        + "; ".join(f"`{c}`" for c in commands)
        + " (see the script's docstring for the protocol). A fresh metric fitted to each "
        f"oracle's applied loop under the true model for the steps given; C_M ≺ 0 at λ = {LAM} "
        f"on {TEST_STATES} states the oracle visits on the test bank.",
        "",
        "| condition | k_p, k_d | test MAUC | states with a saturated input | fit steps "
        "| C_M ≺ 0, fit states | C_M ≺ 0 smooth / applied (test) | W span "
        "| realised rate, Euclidean / in the metric (1/s) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for c in cells:
        mean, ci = c["test_mauc"]
        lines.append(
            f"| {c['condition']} | {c['gains'][0]:g}, {c['gains'][1]:g} "
            f"| {mean:.3f} ± {ci:.3f} | {c['saturated']:.0%} | {c['steps']} "
            f"| {c['fit_fraction_after']:.0%} | {c['smooth']:.0%} / {c['applied']:.0%} "
            f"| {c['W_span']:.0f} | {rate(c, 'euclidean')} / {rate(c, 'metric')} |"
        )
    publish(out.with_suffix(".md"), lines, data.get("machine", {}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
