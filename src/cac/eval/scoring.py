"""Score a controller on a bank: the summary every command reports (SPEC §10).

``cac simulate``, ``cac eval``, the end of every training run and the robustness studies all
report the same figures through :func:`score`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from cac.eval.banks import EvalBank
from cac.eval.controllers import Controller
from cac.eval.harness import bank_env, evaluate, save_evaluation
from cac.eval.perturb import Perturbation, perturb
from cac.eval.timing import inference_time_ms
from cac.systems.base import ControlAffineSystem


def score(
    system: ControlAffineSystem,
    controller: Controller,
    bank: EvalBank,
    perturbation: Perturbation | None = None,
    out: str | Path | None = None,
    title: str = "",
    progress: bool = False,
) -> dict[str, Any]:
    """MAUC mean and 95% CI of ``controller`` on ``bank``, terminations and inference time.

    With ``perturbation`` the plant (not the reference, not the controller's model) is
    perturbed; see :mod:`cac.eval.perturb`. With ``out`` the episode and step tables and the
    tracking plot are written there. A controller with a ``diagnostics()`` method (the Riccati
    controllers count their fallbacks) adds its figures, read after the timing calls.
    """
    p = perturbation or Perturbation()
    plant, acting = perturb(system, controller, p)
    result = evaluate(plant, acting, bank, progress=progress)
    summary: dict[str, Any] = {
        "bank": bank.split,
        "episodes": bank.episodes,
        "mauc_mean": result.mauc_mean,
        "mauc_ci95": result.mauc_ci95,
        "terminated_fraction": float(result.episodes["terminated"].mean()),
        "inference_ms": inference_time_ms(controller, bank_env(system, bank)[1]),
    }
    if not p.is_nominal:
        summary["perturbation"] = dataclasses.asdict(p)
    diagnostics = getattr(controller, "diagnostics", None)
    if callable(diagnostics):
        summary.update(diagnostics())
    if out is not None:
        from cac.eval.plots import plot_tracking

        out = save_evaluation(out, result)
        plot_tracking(system, result, out / "tracking.png", title)
    return summary
