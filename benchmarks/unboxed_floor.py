"""The unboxed NeuralLander: what its references ask, and what a true-model controller reaches.

    python benchmarks/unboxed_floor.py --runs benchmarks/runs/unboxed-neurallander --seeds 10 \\
        --out benchmarks/results/unboxed_neurallander/floor

The system is ``benchmarks/systems/unboxed_neurallander.py`` (U's half-widths × 3, velocities
within ±2 m/s). On its own banks: the share of the test references' steps on a bound of X or at
the reference clip of U, the oracle of ``tracking_floor.py`` (the true residual force cancelled,
PD gains chosen on the validation bank from the same grid), LQR on the true model, and the
finished runs of seeds 0 … S − 1 (``--seeds``) under ``--runs`` scored alike: test MAUC, the
final normalised error, the final |δp_x| behind and ahead, the share of steps at a velocity
bound and with an input clipped to U. Writes ``OUT.{md,json}``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent / "systems"))

from unboxed_neurallander import NeuralLanderUnboxed

from cac.control.lqr import LQRController
from cac.eval.banks import make_bank
from cac.eval.metrics import clustered_mean_ci95
from cac.io import write_json
from cac.runtime import machine_info, publish
from tracking_floor import oracle_row, reference_stats, run_rows, scores

SYSTEM = "unboxed_neurallander:NeuralLanderUnboxed"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--runs", default="benchmarks/runs/unboxed-neurallander")
    parser.add_argument("--seeds", type=int, default=10, help="seeds 0 … S − 1 of each method")
    parser.add_argument("--out", default="benchmarks/results/unboxed_neurallander/floor")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    system = NeuralLanderUnboxed()
    test, validation = make_bank(system, "test"), make_bank(system, "validation")
    refs = reference_stats(system)
    oracle = oracle_row(system, test, validation, "unboxed")
    validated = oracle["validation_mauc"]
    oracle["what"] = f"oracle, gains {oracle['gains'][0]:g}, {oracle['gains'][1]:g}"
    lqr = scores(system, LQRController(system), test)
    rows: list[dict[str, Any]] = [
        oracle,
        {
            "what": "LQR, true model",
            "mauc": clustered_mean_ci95(lqr.pop("mauc"), test.ref_index),
            **lqr,
        },
        *run_rows(args.runs, test, system, "", args.seeds),
    ]
    for row in rows[2:]:
        row["what"] = f"{row['method']} ({row['seeds']} seeds)"

    def shares(values: dict[str, float]) -> str:
        held = [f"{name} {100 * v:.0f}%" for name, v in values.items() if v >= 0.01]
        return ", ".join(held) or "none"

    lines = [
        f"`{SYSTEM}`: test references' steps with a state at X's bound: "
        f"{shares(refs['state_at_bound'])}; with a control at the reference clip 0.75 · U: "
        f"{shares(refs['control_at_clip'])}. The oracle's validation MAUC per gains (k_p, k_d): "
        + ", ".join(f"{g}: {v:.3f}" for g, v in validated.items())
        + ".",
        "",
        "Test bank (100 × 10). MAUC: mean ± 95% CI over episodes clustered by reference "
        "(oracle, LQR) or over seeds (runs). Final: mean normalised error at the last step (± 95% "
        "CI over seeds for the runs). "
        "|δp_x| at the end, in metres, of the episodes that start behind and ahead of their "
        "reference. v_x at bound: share of the robot's steps with |v_x| at X's bound (2 m/s). "
        "Saturated: share of the steps where the plant clips some input to U.",
        "",
        "| controller | test MAUC | final | \\|δp_x\\| end, behind | ahead | v_x at bound "
        "| saturated |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        mean, ci = r["mauc"]
        ci_text = "" if ci is None else f" ± {ci:.3f}"
        final_ci = r.get("final_ci95")
        final = f"{r['final']:.3f}" + ("" if final_ci is None else f" ± {final_ci:.3f}")
        lines.append(
            f"| {r['what']} | {mean:.3f}{ci_text} | {final} | {r['dpx_behind']:.3f} "
            f"| {r['dpx_ahead']:.3f} | {100 * r['v_x_at_bound']:.0f}% "
            f"| {100 * r['saturated']:.0f}% |"
        )
    given = sys.argv[1:] if argv is None else argv
    machine = machine_info(" ".join(["python benchmarks/unboxed_floor.py", *given]))
    out = Path(args.out)
    title = "# The unboxed NeuralLander: references, oracle, LQR and the trained runs"
    publish(out.with_suffix(".md"), [title, "", *lines], machine)
    write_json(out.with_suffix(".json"), {"machine": machine, "references": refs, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
