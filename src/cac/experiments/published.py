"""The paper's published Table 1 (SPEC §11), to print beside this package's results.

MAUC, mean and 95% CI over 10 seeds, as published: the authors' budgets (15M / 15M / 31M / 93M
steps) and their own 10 × 10 evaluation episodes, so not the episodes of this package's banks.
"""

from __future__ import annotations

TABLE1: dict[tuple[str, str], tuple[float, float]] = {
    ("cac", "car"): (1.7, 0.24),
    ("cac", "pvtol"): (2.7, 0.38),
    ("cac", "neurallander"): (2.0, 0.05),
    ("cac", "quadrotor"): (7.1, 0.41),
    ("c3m", "car"): (2.3, 0.56),
    ("c3m", "pvtol"): (13.0, 1.8),
    ("c3m", "neurallander"): (2.2, 0.16),
    ("c3m", "quadrotor"): (7.7, 0.84),
    ("ppo", "car"): (2.2, 0.36),
    ("ppo", "pvtol"): (4.4, 0.57),
    ("ppo", "neurallander"): (2.5, 0.13),
    ("ppo", "quadrotor"): (14.0, 1.8),
    ("sd-lqr", "car"): (1.6, 0.065),
    ("sd-lqr", "pvtol"): (13.0, 1.7),
    ("sd-lqr", "neurallander"): (2.4, 0.10),
    ("sd-lqr", "quadrotor"): (7.5, 0.35),
    ("lqr", "car"): (1.5, 0.044),
    ("lqr", "pvtol"): (13.0, 1.6),
    ("lqr", "neurallander"): (2.7, 0.17),
    ("lqr", "quadrotor"): (7.2, 0.37),
}
"""(method, system) → (MAUC mean, 95% CI half-width) of the paper's Table 1."""


def published_cell(method: str, system: str, latex: bool = False) -> str:
    """The paper's figure for (method, system) as ``mean ± ci``, or a dash where it has none."""
    found = TABLE1.get((method, system))
    if found is None:
        return "--" if latex else "–"
    pm = r" $\pm$ " if latex else " ± "
    return f"{found[0]:.2g}{pm}{found[1]:.2g}"
