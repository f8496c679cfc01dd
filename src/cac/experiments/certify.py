"""The certificate report of ``cac certify``: the CCM conditions on two sets of states.

States come from two sets: uniform over X (with a reference point x* = x − e, e ~ U(Xₑ), and
u* ~ U(0.75·U)), and the states visited by the controller on the test bank. On each, the
conditions are evaluated under the learned model (what training saw) and under the true model.
A metric can first be fitted to the frozen controller (:func:`fit_to_controller`) on states it
visits on the validation bank, never on the test bank the report then certifies on.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from cac.certificates.fit import MetricFit, MetricFitConfig, fit_feedback_metric, still_rising
from cac.certificates.metric import MetricGenerator
from cac.certificates.statistics import (
    condition_stats,
    conditions,
    realised_contraction,
    uniform_states,
)
from cac.checkpoints import saved_kind
from cac.eval.banks import EvalBank, make_bank
from cac.eval.controllers import OpenLoop
from cac.eval.harness import rollout, visited_states
from cac.models.c3m import C3MController, load_c3m
from cac.models.policy import GaussianPolicy, PolicyController, load_policy
from cac.sim.tracking import Observation
from cac.systems.base import ControlAffineSystem


def load_feedback_policy(path: str | Path) -> GaussianPolicy | C3MController:
    """The feedback law saved at ``path``: a PPO or CAC actor, or a C3M controller."""
    if saved_kind(path, "policy") == "cac-c3m":
        return load_c3m(path)
    return load_policy(path)


def trajectory_states(
    system: ControlAffineSystem,
    policy: GaussianPolicy | C3MController | None,
    count: int,
    seed: int,
    bank_name: str = "test",
) -> Observation:
    """States where the controller acted on a bank (δu = 0 without a policy)."""
    bank = make_bank(system, bank_name)
    controller = OpenLoop(system.m) if policy is None else PolicyController(policy)
    return visited_states(
        bank, rollout(system, controller, bank), count, torch.Generator().manual_seed(seed)
    )


FIT_BANK = "validation"
"""The bank whose visited states a metric is fitted on: not the test bank it is reported on."""
FIT_STATES = 8192
"""Visited states a metric is fitted on, by default."""


def episode_trajectories(
    system: ControlAffineSystem,
    policy: GaussianPolicy | C3MController | None,
    episodes: int,
    bank_name: str = "test",
    plant: ControlAffineSystem | None = None,
) -> tuple[Observation, Tensor]:
    """The controller's whole episodes on up to ``episodes`` references of ``system``'s bank,
    the first initial error of each (references spread evenly over the bank), tracked on
    ``plant`` (a perturbed copy of ``system``, as ``cac robustness`` scores it; None: the
    system itself): the observations at every step, fields (E, L + 1, ·), and the steps T it
    acted in each, (E,)."""
    bank = make_bank(system, bank_name)
    refs = bank.references.size
    chosen = torch.linspace(0, refs - 1, min(episodes, refs)).round().long().unique()
    index = chosen * (bank.episodes // refs)
    bank = EvalBank(
        bank.system, bank.split, bank.references, bank.ref_index[index], bank.x_err[index]
    )
    controller = OpenLoop(system.m) if policy is None else PolicyController(policy)
    r = rollout(system if plant is None else plant, controller, bank)
    E, K = r.x.shape[0], r.x.shape[1]
    step = torch.arange(K).expand(E, K)
    ref = bank.ref_index[:, None].expand(E, K)
    x_ref, u_ref = bank.references.at(ref.reshape(-1), step.reshape(-1))
    t = (step.float() / bank.references.max_steps)[..., None]
    return Observation(r.x, x_ref.reshape(E, K, -1), u_ref.reshape(E, K, -1), t), r.steps


def fit_to_controller(
    model: ControlAffineSystem,
    true: ControlAffineSystem,
    cmg: MetricGenerator,
    policy: GaussianPolicy | C3MController | None,
    lam: float,
    config: MetricFitConfig,
    states: int = FIT_STATES,
    seed: int = 0,
) -> MetricFit:
    """Fit ``cmg``'s mean metric in place to the frozen controller (δu = 0 without a policy)
    under ``model``, on up to ``states`` states the controller visits on the validation bank of
    the ``true`` system (the simulator); the states and the minibatches are drawn from
    ``seed``."""
    fit_states = trajectory_states(true, policy, states, seed, FIT_BANK)
    feedback = None if policy is None else policy.mean
    generator = torch.Generator().manual_seed(seed)
    return fit_feedback_metric(cmg, model, fit_states, feedback, lam, config, generator)


def certify(
    learned: ControlAffineSystem,
    true: ControlAffineSystem,
    cmg: MetricGenerator,
    policy: GaussianPolicy | C3MController | None = None,
    lam: float = 0.5,
    samples: int = 2048,
    seed: int = 0,
    episodes: int = 0,
) -> dict[str, Any]:
    """The certificate report: condition statistics per state set and per model, and with
    ``episodes`` > 0 the contraction the loop realises over that many whole test-bank
    episodes under the true model (:func:`~cac.certificates.statistics.realised_contraction`)."""
    if cmg.n != true.n or learned.n != true.n:
        raise ValueError(
            f"the metric is for n = {cmg.n}, the dynamics for n = {learned.n}, "
            f"the system {true.name} has n = {true.n}"
        )
    feedback = None if policy is None else policy.mean
    sets = {
        "uniform": uniform_states(true, samples, seed),
        "trajectory": trajectory_states(true, policy, samples, seed + 1),
    }
    report: dict[str, Any] = {
        "system": true.name,
        "lam": lam,
        "controller": "open loop (δu = 0)" if policy is None else "policy mean",
        "driftless": true.spec.driftless,
        "conditions": list(conditions(true)),
    }
    for set_name, states in sets.items():
        report[set_name] = {
            model_name: condition_stats(model, cmg, states, feedback, lam)
            for model_name, model in (("learned", learned), ("true", true))
        }
    if episodes > 0:
        trajectory, steps = episode_trajectories(true, policy, episodes)
        report["episodes"] = realised_contraction(
            true, cmg, trajectory, steps, feedback, true.spec.dt, lam
        )
    return report


def format_report(report: dict[str, Any]) -> str:
    """The report as a plain-text table."""
    lines = [
        f"CCM certificate: {report['system']}, λ = {report['lam']}, controller: "
        f"{report['controller']}",
        f"conditions: {', '.join(report['conditions'])}",
    ]
    fit = report.get("fit")
    if fit is not None:
        lines.append(
            f"metric fitted to the controller's {fit.get('loop', 'smooth')} loop "
            f"({fit['start']}, {fit['steps']} steps under "
            f"{fit['model']}, {fit['states']} visited {fit['bank']}-bank states): C_M≺0 there "
            f"{fit['fraction_before']:.1%} → {fit['fraction_after']:.1%}"
        )
        trace = fit.get("trace", ())
        if still_rising(trace):
            lines.append(
                f"  still rising: {trace[-2][1]:.1%} at step {trace[-2][0]}, "
                f"{trace[-1][1]:.1%} at {trace[-1][0]}; more --fit-steps may certify more"
            )
    if report["driftless"]:
        lines.append(
            "  (driftless, f ≡ 0: C_W1 = 2λ·B⊥ᵀWB⊥ ≻ 0 for every W, so Eq. 4 cannot hold and "
            "C_W1, C_W2 are shown for reference only)"
        )
    lines.append(
        f"{'states':<11}{'model':<9}{'C_M≺0':>7}{'@λ/10':>7}{'any K':>7}{'applied':>8}"
        f"{'sat':>6}{'loop<−λ':>8}{'C_W1≺0':>8}"
        f"{'λmax C_M med/p95':>22}{'λmax C_W1 med/p95':>22}{'‖C_W2‖ med/p95':>20}{'W span':>8}"
    )
    for set_name in ("uniform", "trajectory"):
        for model_name, s in report[set_name].items():
            m, w1, w2 = s["C_M_max_eig"], s["C_W1_max_eig"], s["C_W2_fro"]
            lines.append(
                f"{set_name:<11}{model_name:<9}{s['C_M_negative_fraction']:>7.1%}"
                f"{s['C_M_negative_fraction_lam_over_10']:>7.1%}"
                f"{s['C_M_attainable_fraction']:>7.1%}"
                f"{s['C_M_applied_negative_fraction']:>8.1%}{s['saturated_fraction']:>6.0%}"
                f"{s['closed_loop_contracting_fraction']:>8.1%}"
                f"{s['C_W1_negative_fraction']:>8.1%}"
                f"{m['median']:>11.3g}/{m['p95']:<10.3g}{w1['median']:>11.3g}/{w1['p95']:<10.3g}"
                f"{w2['median']:>9.3g}/{w2['p95']:<10.3g}{s['W_span']:>8.3g}"
            )
    realised = report.get("episodes")
    if realised is not None:
        for name in ("euclidean", "metric"):
            r = realised[name]
            lines.append(
                f"{realised['episodes']} whole test-bank episodes, true model, {name}: realised "
                f"rate median {r['rate_median']:.3g}/s (5th percentile {r['rate_p05']:.3g}), "
                f"at λ or faster in {r['fraction_at_lam']:.1%}"
            )
    lines.append(
        "C_M≺0 at λ and at λ/10; any K: states where some gain would make C_M ≺ 0 with this "
        "metric and control (Finsler's lemma); applied: C_M≺0 on the loop the plant runs (u "
        "clipped to U, no gain on a saturated input); sat: states where some input saturates; "
        "loop<−λ: states where every eigenvalue of the "
        "closed loop's Jacobian A + BK has real part below −λ; W span: max λ_max(W) ÷ min λ_min(W) "
        "over the states"
    )
    return "\n".join(lines)
