"""How well can anything track the NeuralLander's references? A true-model oracle beside the runs.

    python benchmarks/tracking_floor.py --runs benchmarks/runs/contraction --out benchmarks/results

Every method trained on the NeuralLander ends its test episodes at ~0.3 of the initial error,
and their test MAUCs lie within 0.015 of each other. This asks whether the task, not the
controllers, sets that floor. The oracle knows the true model: it cancels the residual force's
difference, δu = −(F_a(x) − F_a(x*))/m − k_p δp − k_d δv, and the simulator clips u* + δu to U
as for every controller. Its gains (k_p, k_d) are chosen on the **validation** bank, per
condition, from a small grid; the table gives its test-bank scores. The conditions lift, one at
a time and together, the two constraints the simulator imposes: the control box U (its
half-widths × 100 around its centre) and the state box X along the velocities (clip to
[−2, 2] m/s instead of [−1, 1]), with the references of the nominal task kept. Beside the oracle,
every finished NeuralLander run under ``--runs`` on the nominal task; and, for every built-in
system, how much of its test bank's references run along a bound of X or of U, and LQR on the
true model under the same four conditions.
Writes ``OUT/tracking_floor.{md,json}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from torch import Tensor

from cac.control.lqr import LQRController
from cac.eval.banks import EvalBank, make_bank
from cac.eval.controllers import Controller
from cac.eval.harness import rollout
from cac.eval.metrics import clustered_mean_ci95, mauc, mean_ci95, normalised_error
from cac.runs import find_runs, load_controller
from cac.runtime import machine_info, write_report
from cac.sim.tracking import Observation
from cac.systems import make_system, system_name
from cac.systems.base import ControlAffineSystem
from cac.systems.neural_lander import NeuralLander

GAINS = ((4.0, 4.0), (9.0, 6.0), (25.0, 10.0), (100.0, 20.0))
"""(k_p, k_d) tried for the oracle: critically damped or close, natural frequency 2–10 rad/s."""
CONDITIONS = (("nominal", 1.0, 1.0), ("U × 100", 100.0, 1.0), ("X × 2", 1.0, 2.0))
CONDITIONS += (("U × 100, X × 2", 100.0, 2.0),)
"""(label, factor on U's half-widths, factor on X's half-widths off the positions: for the
NeuralLander, X × 2 clips the velocities to [−2, 2] m/s instead of [−1, 1])."""
AT_BOUND = 0.999
REFERENCE_SYSTEMS = ("car", "pvtol", "neurallander", "quadrotor", "turtlebot")


class Oracle:
    """δu = −(F_a(x) − F_a(x*))/m − k_p δp − k_d δv with the true residual F_a."""

    def __init__(self, system: NeuralLander, kp: float, kd: float) -> None:
        self.system, self.kp, self.kd = system, kp, kd

    def __call__(self, obs: Observation) -> Tensor:
        s = self.system
        residual = (s.aero_force(obs.x) - s.aero_force(obs.x_ref)) / s.params.mass
        error = obs.x - obs.x_ref
        return -residual - self.kp * error[:, :3] - self.kd * error[:, 3:]


def relaxed(name: str, u_factor: float, x_factor: float) -> ControlAffineSystem:
    """System ``name`` with U's half-widths × ``u_factor`` and X's × ``x_factor`` along the
    coordinates that are not positions (the box the simulator clips the state to; positions
    keep theirs, whose bounds end an episode, and wrapped angles their [0, 2π]), both about
    their centres."""
    nominal = make_system(name)
    spec = nominal.spec

    def widen(bounds: tuple, factor: float, keep: tuple[int, ...] = ()) -> tuple:
        lo, hi = bounds
        centre = [(a + b) / 2 for a, b in zip(lo, hi, strict=True)]
        return tuple(
            tuple(
                v if i in keep else c + factor * (v - c)
                for i, (c, v) in enumerate(zip(centre, side, strict=True))
            )
            for side in (lo, hi)
        )

    changed = dataclasses.replace(
        spec,
        u_bounds=widen(spec.u_bounds, u_factor),
        x_bounds=widen(spec.x_bounds, x_factor, spec.position_idx + spec.wrapped_idx),
    )
    return type(type(nominal).__name__, (type(nominal),), {"SPEC": changed})()


def scores(system: ControlAffineSystem, controller: Controller, bank: EvalBank) -> dict[str, Any]:
    """MAUC per episode, the mean final normalised error, the final |δp_x| of episodes that
    start behind (δp_x < 0) and ahead of their reference, the share of steps at X's bound on
    v_x, and the share of steps where the plant clips some input to U (both over the steps the
    episodes ran)."""
    r = rollout(system, controller, bank)
    norm = normalised_error(r.error_norm)
    final = norm.gather(1, r.steps[:, None])[:, 0]
    last = r.steps[:, None, None].expand(-1, 1, r.x.shape[2])
    dpx_end = (r.x.gather(1, last) - r.x_ref.gather(1, last))[:, 0, 0]
    behind = bank.x_err[:, 0] < 0
    # r.u is what the plant applied, already clipped to U; steps past an episode's end are padding.
    at_u_bound = ((r.u <= system.u_min.to(r.u)) | (r.u >= system.u_max.to(r.u))).any(-1)
    live = torch.arange(r.u.shape[1])[None, :] < r.steps[:, None]
    # x[:, k + 1] is the state control k led to.
    at_x_bound = r.x[:, 1:, 3].abs() >= AT_BOUND * system.x_max[3]
    return {
        "mauc": mauc(norm, r.steps, r.length, system.spec.dt),
        "final": float(final.mean()),
        "dpx_behind": float(dpx_end[behind].abs().mean()),
        "dpx_ahead": float(dpx_end[~behind].abs().mean()),
        "v_x_at_bound": float(at_x_bound[live].float().mean()),
        "saturated": float(at_u_bound[live].float().mean()),
    }


def reference_stats(system: ControlAffineSystem) -> dict[str, dict[str, float]]:
    """Fractions of the test bank's reference steps with each state coordinate at its bound in
    X (within 0.1% of the box's width) and each control at the reference clip ref_clip · U."""
    refs, clip = make_bank(system, "test").references, system.spec.ref_clip
    width = system.x_max - system.x_min
    near = 1e-3 * width
    at_x = (refs.x <= system.x_min + near) | (refs.x >= system.x_max - near)
    at_u = (refs.u <= clip * system.u_min + 1e-4) | (refs.u >= clip * system.u_max - 1e-4)
    spec = system.spec
    return {
        "state_at_bound": dict(
            zip(spec.state_names, at_x.float().mean((0, 1)).tolist(), strict=True)
        ),
        "control_at_clip": dict(
            zip(spec.control_names, at_u.float().mean((0, 1)).tolist(), strict=True)
        ),
    }


def oracle_row(
    system: NeuralLander, test: EvalBank, validation: EvalBank, label: str
) -> dict[str, Any]:
    """The oracle on ``system`` with the gains of :data:`GAINS` whose validation MAUC is the
    lowest (each gain's in ``validation_mauc``), scored on ``test`` (:func:`scores`)."""
    validated = {
        g: float(scores(system, Oracle(system, *g), validation)["mauc"].mean()) for g in GAINS
    }
    chosen = min(GAINS, key=validated.__getitem__)
    result = scores(system, Oracle(system, *chosen), test)
    return {
        "what": f"oracle, {label}",
        "gains": list(chosen),
        "validation_mauc": {f"{g[0]:g}, {g[1]:g}": v for g, v in validated.items()},
        "mauc": clustered_mean_ci95(result.pop("mauc"), test.ref_index),
        **result,
    }


def oracle_rows(test: EvalBank, validation: EvalBank) -> list[dict[str, Any]]:
    return [
        oracle_row(
            cast(NeuralLander, relaxed("neurallander", u_factor, x_factor)),
            test,
            validation,
            label,
        )
        for label, u_factor, x_factor in CONDITIONS
    ]


def run_rows(
    root: str,
    test: EvalBank,
    system: ControlAffineSystem,
    label: str,
    seeds: int | None = None,
) -> list[dict[str, Any]]:
    """Per method, the finished runs of ``system`` under ``root`` (seeds below ``seeds``, if
    given) scored on ``test`` (:func:`scores`): means over seeds, the MAUC's and the final
    error's 95% CI, and each seed's final error."""
    cells: dict[str, list[dict[str, Any]]] = {}
    records, _ = find_runs(root)
    for record in records:
        if (
            system_name(record.system) == system.name
            and (seeds is None or record.seed < seeds)
            and (Path(record.path) / "policy.pt").is_file()
        ):
            run = scores(system, load_controller(record.path), test)
            cells.setdefault(record.method, []).append({**run, "seed": record.seed})
    rows = []
    for method, per_seed in sorted(cells.items()):
        rows.append(
            {
                "what": f"{method} {label}",
                "method": method,
                "seeds": len(per_seed),
                "mauc": mean_ci95([float(s["mauc"].mean()) for s in per_seed]),
                **{
                    k: float(np.mean([s[k] for s in per_seed]))
                    for k in ("final", "dpx_behind", "dpx_ahead", "v_x_at_bound", "saturated")
                },
                "final_ci95": mean_ci95([s["final"] for s in per_seed])[1],
                "final_per_seed": {str(s["seed"]): s["final"] for s in per_seed},
            }
        )
    return rows


def lqr_rows(root: str) -> list[dict[str, Any]]:
    """Per system: the test MAUC of LQR on the **true** model (linearised at each (x*ₖ, u*ₖ),
    Q = I, R = I) under every condition, and the mean test MAUC over seeds of each method
    trained on the nominal task under ``root`` (``summary.json``)."""
    records, _ = find_runs(root)
    rows = []
    for name in REFERENCE_SYSTEMS:
        test = make_bank(make_system(name), "test")
        lqr = {}
        for label, u_factor, x_factor in CONDITIONS:
            system = relaxed(name, u_factor, x_factor)
            r = rollout(system, LQRController(system), test)
            per_episode = mauc(normalised_error(r.error_norm), r.steps, r.length, system.spec.dt)
            lqr[label] = clustered_mean_ci95(per_episode, test.ref_index)
        trained: dict[str, list[float]] = {}
        for record in records:
            if record.system == name and record.preset == "quick":
                trained.setdefault(record.method, []).append(float(record.summary["mauc_mean"]))
        rows.append(
            {
                "system": name,
                "lqr": lqr,
                "trained": {m: (float(np.mean(v)), len(v)) for m, v in sorted(trained.items())},
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", default="benchmarks/runs/contraction")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    nominal = make_system("neurallander")
    test, validation = make_bank(nominal, "test"), make_bank(nominal, "validation")
    refs = {name: reference_stats(make_system(name)) for name in REFERENCE_SYSTEMS}
    rows = oracle_rows(test, validation) + run_rows(
        args.runs, test, nominal, "(trained runs), nominal"
    )
    lqr = lqr_rows(args.runs)

    def shares(values: dict[str, float]) -> str:
        held = [f"{name} {100 * v:.0f}%" for name, v in values.items() if v >= 0.01]
        return ", ".join(held) or "none"

    table = [
        "Test banks' references (100 each): the share of reference steps with a state "
        "coordinate at its bound in X (listed where ≥ 1%), and with a control at the reference "
        "clip 0.75 · U. A reference that runs along a bound the simulator clips the robot to "
        "cannot be caught up with from behind.",
        "",
        "| system | state at X's bound | control at 0.75 · U |",
        "|---|---|---|",
        *(
            f"| {name} | {shares(r['state_at_bound'])} | {shares(r['control_at_clip'])} |"
            for name, r in refs.items()
        ),
        "",
        "The NeuralLander:",
        "",
        "Test bank (100 × 10). MAUC: mean ± 95% CI over episodes clustered by reference "
        "(oracle) or over seeds (runs). "
        "Final: mean normalised error at the last step. |δp_x| at the end, in metres, of the "
        "episodes that start behind and ahead of their reference. v_x at bound: share of the "
        "robot's steps with |v_x| at X's bound.",
        "",
        "| controller, condition | gains (k_p, k_d) / seeds | test MAUC | final | "
        "\\|δp_x\\| end, behind | ahead | v_x at bound |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        mean, ci = r["mauc"]
        how = f"{r['gains'][0]:g}, {r['gains'][1]:g}" if "gains" in r else str(r["seeds"])
        ci_text = "" if ci is None else f" ± {ci:.3f}"
        table.append(
            f"| {r['what']} | {how} | {mean:.3f}{ci_text} | {r['final']:.3f} "
            f"| {r['dpx_behind']:.3f} | {r['dpx_ahead']:.3f} | {100 * r['v_x_at_bound']:.0f}% |"
        )
    labels = [label for label, _, _ in CONDITIONS]
    table += [
        "",
        "Every system: test MAUC (mean ± 95% CI clustered by reference) of LQR on the true "
        "model, under the nominal boxes and with U or X (off the positions) widened; beside "
        "it, the mean test MAUC over seeds of each method trained on the nominal task "
        "(`quick`; seeds in brackets). LQR is no bound on what a controller can reach (the "
        "learned policies beat it on PVTOL by 3×, and a wider X lets its linear feedback "
        "stray further); where widening U alone lowers its score a lot, that box binds.",
        "",
        "| system | "
        + " | ".join(f"true-model LQR, {label}" for label in labels)
        + " | trained (nominal) |",
        "|---|" + "---:|" * len(labels) + "---|",
    ]
    for row in lqr:
        cells = " | ".join(
            f"{row['lqr'][label][0]:.3f} ± {row['lqr'][label][1]:.3f}" for label in labels
        )
        trained = ", ".join(f"{m} {v:.3f} ({k})" for m, (v, k) in row["trained"].items())
        table.append(f"| {row['system']} | {cells} | {trained or '–'} |")
    given = sys.argv[1:] if argv is None else argv
    write_report(
        Path(args.out),
        "tracking_floor",
        "NeuralLander: what the task lets any controller reach",
        table,
        machine_info(" ".join(["python benchmarks/tracking_floor.py", *given])),
        {"references": refs, "rows": rows, "lqr": lqr},
    )
    print("\n".join(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
