"""What can a controller that knows the true model reach on each system's test bank? An MPC oracle.

    python benchmarks/mpc_floor.py --systems car,pvtol,neurallander,quadrotor,turtlebot

The trained methods tie on the NeuralLander and the Quadrotor (issue 12), and the NeuralLander's
tie is the task's (``tracking_floor.md``: a feedback-linearising oracle scores the same). This
asks the same of every system with one controller that needs nothing system-specific: model
predictive control on the **true** model and the simulator's own step rule (Euler, U and X
clipped), solved by gradient descent through the batched simulator.

At every step each episode plans H controls u₀ … u_{H−1} inside U (u = centre + half-width ·
tanh z, so the plan never leaves the box), minimising Σₕ ‖δx_{h}‖, the MAUC's integrand (the
unsquared norm of the state error, angles wrapped; steps past the reference's end do not count),
with ``iterations`` Adam steps from the previous plan shifted by one step; it applies u₀. Two
variants:

- ``preview``: the plan tracks the reference's true future x*_{k+1} … x*_{k+H}. No policy of
  this package sees the future (they observe x, x*ₖ, u*ₖ, t), so this is what the task allows a
  controller with perfect foresight, not a bound the methods could meet.
- ``held``: the plan tracks the reference extrapolated with u*ₖ held for H steps, from x*ₖ:
  what a controller that sees only today's (x*ₖ, u*ₖ), as the policies do, can predict.

The optimiser is local, so its score is an upper bound on the best such controller's, not the
optimum: below the trained methods it proves the task leaves room, above them it proves nothing.
On 2026-12-17 it beat them on the Quadrotor (with preview), matched PPO on the Car and diverged
on PVTOL (Adam overshoots on the chain from rotor thrusts through φ to p_x;
``results/mpc_floor.md``). Horizon and step size are chosen per system and variant on the
**validation** bank (20 × 5) from a small grid; the table gives the test-bank score (100 × 10,
mean ± 95% CI clustered by reference) beside the mean test MAUC of every method trained
(`quick`) under ``--runs`` and of LQR/SD-LQR under ``--baselines``.
Writes ``OUT/mpc_floor.{md,json}``; rows of an existing ``mpc_floor.json`` for the systems and
variants not run this time are kept, each with the command that made it.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from cac.eval.banks import EvalBank, make_bank
from cac.eval.harness import rollout
from cac.eval.metrics import clustered_mean_ci95, mauc, normalised_error
from cac.runs import find_runs
from cac.runtime import machine_info, write_report
from cac.sim.step_rule import euler_step
from cac.sim.tracking import Observation
from cac.systems import make_system
from cac.systems.base import ControlAffineSystem

SYSTEMS = ("car", "pvtol", "neurallander", "quadrotor", "turtlebot")
HORIZONS_S = (1.2, 2.4)
"""Planning horizons tried by default, in seconds (H = horizon / dt steps). On the Quadrotor's
validation bank (preview, 20 steps) 0.6 s gave 5.05–5.17 and 1.2 s 4.33: a short plan is
myopic for a chain of integrators from thrust rate to position."""
STEP_SIZES = (0.2,)
"""Adam step sizes on z tried by default (0.5 was no better than 0.2 at 0.6 s)."""
ITERATIONS = 20
"""Adam steps per control step (the warm start carries the plan from step to step)."""
_EDGE = 1 - 1e-6
"""|tanh z| at which a control on its bound is started (atanh(1) is infinite)."""


class MPCOracle:
    """Shooting MPC on the true model with the simulator's step rule, batched over episodes.

    Called once per step of :func:`cac.eval.harness.rollout` (it counts the steps itself), with
    the bank whose episodes it is controlling; returns δu = u₀ − u*ₖ: (E, m).
    """

    def __init__(
        self,
        system: ControlAffineSystem,
        bank: EvalBank,
        horizon: int,
        step_size: float,
        iterations: int = ITERATIONS,
        preview: bool = True,
    ) -> None:
        self.system, self.bank = system, bank
        self.horizon, self.step_size, self.iterations = horizon, step_size, iterations
        self.preview = preview
        self.k = 0
        self.z: Tensor | None = None
        lo, hi = system.u_min.double(), system.u_max.double()
        self.centre, self.half = (hi + lo) / 2, (hi - lo) / 2

    def _to_z(self, u: Tensor) -> Tensor:
        return torch.atanh(((u - self.centre) / self.half).clamp(-_EDGE, _EDGE))

    def _targets(self, obs: Observation) -> tuple[Tensor, Tensor, Tensor]:
        """x*_{k+1…k+H}: (E, H, n), u*_{k…k+H−1}: (E, H, m) and the mask of steps that are
        scored, inside the reference: (E, H)."""
        refs, ref = self.bank.references, self.bank.ref_index
        h = torch.arange(1, self.horizon + 1)
        scored = (self.k + h)[None, :] <= refs.length[ref][:, None]
        if self.preview:
            steps = range(self.k, self.k + self.horizon + 1)
            pairs = [refs.at(ref, torch.full_like(ref, k)) for k in steps]
            x_ref = torch.stack([p[0] for p in pairs[1:]], 1)
            u_ref = torch.stack([p[1] for p in pairs[:-1]], 1)
            return x_ref.double(), u_ref.double(), scored
        # Extrapolate the reference from (x*ₖ, u*ₖ) with u*ₖ held, by the same step rule.
        x, u = obs.x_ref.double(), obs.u_ref.double()
        xs = []
        for _ in range(self.horizon):
            x, _ = euler_step(self.system, x, u)
            xs.append(x)
        return torch.stack(xs, 1), u[:, None].expand(-1, self.horizon, -1), scored

    def __call__(self, obs: Observation) -> Tensor:
        x_ref, u_ref, scored = self._targets(obs)
        if self.z is None:
            self.z = self._to_z(u_ref)
        else:
            self.z = torch.cat((self.z[:, 1:], self.z[:, -1:]), 1)
        z = self.z.clone().requires_grad_(True)
        optimiser = torch.optim.Adam([z], lr=self.step_size)
        x0 = obs.x.double()
        with torch.enable_grad():
            for _ in range(self.iterations):
                u = self.centre + self.half * torch.tanh(z)
                x, cost = x0, x0.new_zeros(x0.shape[0])
                for h in range(self.horizon):
                    x, _ = euler_step(self.system, x, u[:, h])
                    e = self.system.state_error(x, x_ref[:, h])
                    cost = cost + scored[:, h] * torch.sqrt((e * e).sum(-1) + 1e-12)
                optimiser.zero_grad(set_to_none=True)
                cost.sum().backward()
                optimiser.step()
        self.z = z.detach()
        self.k += 1
        u0 = self.centre + self.half * torch.tanh(self.z[:, 0])
        return (u0 - obs.u_ref.double()).to(obs.x.dtype)


def oracle_mauc(system: ControlAffineSystem, bank: EvalBank, **options: Any) -> Tensor:
    """Per-episode MAUC of a fresh :class:`MPCOracle` on ``bank``: (E,)."""
    r = rollout(system, MPCOracle(system, bank, **options), bank)
    return mauc(normalised_error(r.error_norm), r.steps, r.length, system.spec.dt)


def oracle_row(
    name: str, preview: bool, horizons_s: tuple[float, ...], step_sizes: tuple[float, ...]
) -> dict[str, Any]:
    """The oracle's configuration chosen on the validation bank and its test-bank score."""
    system = make_system(name)
    validation, test = make_bank(system, "validation"), make_bank(system, "test")
    tried = []
    for seconds, lr in itertools.product(horizons_s, step_sizes):
        horizon = max(1, round(seconds / system.spec.dt))
        start = time.perf_counter()
        score = oracle_mauc(system, validation, horizon=horizon, step_size=lr, preview=preview)
        tried.append(
            {
                "horizon_s": seconds,
                "horizon": horizon,
                "step_size": lr,
                "validation_mauc": float(score.mean()),
                "seconds": time.perf_counter() - start,
            }
        )
        print(f"{name} preview={preview} {tried[-1]}", flush=True)
    best = min(tried, key=lambda t: t["validation_mauc"])
    start = time.perf_counter()
    scores = oracle_mauc(
        system, test, horizon=best["horizon"], step_size=best["step_size"], preview=preview
    )
    return {
        "system": name,
        "variant": "preview" if preview else "held",
        "chosen": best,
        "tried": tried,
        "test_mauc": clustered_mean_ci95(scores, test.ref_index),
        "test_seconds": time.perf_counter() - start,
    }


def trained_means(roots: list[str]) -> dict[str, dict[str, tuple[float, int]]]:
    """Per system and method: the mean test MAUC over finished ``quick`` seeds, and how many."""
    cells: dict[str, dict[str, list[float]]] = {}
    for root in roots:
        records, _ = find_runs(root)
        for record in records:
            if record.preset == "quick":
                cells.setdefault(record.system, {}).setdefault(record.method, []).append(
                    float(record.summary["mauc_mean"])
                )
    return {
        system: {m: (float(np.mean(v)), len(v)) for m, v in sorted(methods.items())}
        for system, methods in cells.items()
    }


def kept_rows(path: Path, new: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows of an earlier ``mpc_floor.json`` at ``path`` whose (system, variant) ``new``
    does not recompute."""
    if not path.is_file():
        return []
    done = {(r["system"], r["variant"]) for r in new}
    earlier = json.loads(path.read_text())["results"]["rows"]
    return [r for r in earlier if (r["system"], r["variant"]) not in done]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--systems", default=",".join(SYSTEMS))
    parser.add_argument("--variants", default="preview,held")
    parser.add_argument("--horizons", default=",".join(map(str, HORIZONS_S)), help="seconds")
    parser.add_argument("--step-sizes", default=",".join(map(str, STEP_SIZES)))
    parser.add_argument("--runs", default="benchmarks/runs/contraction")
    parser.add_argument("--baselines", default="benchmarks/runs/baselines")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    variants = args.variants.split(",")
    unknown = set(variants) - {"preview", "held"}
    if unknown:
        parser.error(f"unknown --variants {sorted(unknown)}; choose from preview, held")
    horizons = tuple(float(v) for v in args.horizons.split(","))
    step_sizes = tuple(float(v) for v in args.step_sizes.split(","))
    rows = [
        oracle_row(name, variant == "preview", horizons, step_sizes)
        for name in args.systems.split(",")
        for variant in variants
    ]
    given = sys.argv[1:] if argv is None else argv
    command = " ".join(["python benchmarks/mpc_floor.py", *given])
    for row in rows:
        row["command"] = command
    rows = kept_rows(Path(args.out) / "mpc_floor.json", rows) + rows
    rows.sort(key=lambda r: SYSTEMS.index(r["system"]) if r["system"] in SYSTEMS else 99)
    trained = trained_means([args.runs, args.baselines])
    table = [
        "Test bank (100 × 10), `quick` budgets for the trained methods. Oracle: MPC on the "
        "true model, mean ± 95% CI over episodes clustered by reference; its horizon H and step "
        "size were chosen on the validation bank. Trained: mean test MAUC over seeds (seeds in "
        "brackets).",
        "",
        "| system | oracle | H (s) | step size | test MAUC | s (test bank) | trained (nominal) |",
        "|---|---|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        mean, ci = r["test_mauc"]
        methods = trained.get(r["system"], {})
        beside = ", ".join(f"{m} {v:.3f} ({k})" for m, (v, k) in methods.items()) or "–"
        table.append(
            f"| {r['system']} | {r['variant']} | {r['chosen']['horizon_s']:g} "
            f"| {r['chosen']['step_size']:g} | {mean:.3f} ± {ci:.3f} | {r['test_seconds']:.0f} "
            f"| {beside} |"
        )
    write_report(
        Path(args.out),
        "mpc_floor",
        "What a controller that knows the true model reaches: an MPC oracle per system",
        table,
        machine_info(command),
        {"rows": rows, "trained": trained},
    )
    print("\n".join(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
