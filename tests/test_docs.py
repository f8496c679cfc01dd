"""The documentation (docs/): the tutorials' examples run and say what the pages claim, and the
API reference has a page for every part of the package."""

from __future__ import annotations

import ast
import importlib
import math
import re
from pathlib import Path
from types import ModuleType

import pytest
import torch
from gymnasium.utils.env_checker import check_env

from cac.eval.banks import make_bank
from cac.eval.controllers import Controller, OpenLoop
from cac.eval.scoring import score
from cac.sim.gym_env import TrackingGymEnv
from cac.systems import make_system
from cac.systems.derivatives import batched_jacobian

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PACKAGE = ROOT / "src" / "cac"


@pytest.fixture
def examples(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make docs/examples importable, as a user's working directory would."""
    monkeypatch.syspath_prepend(str(DOCS / "examples"))


def _example(name: str) -> ModuleType:
    return importlib.import_module(name)


def _python_blocks(page: str, section: str) -> list[str]:
    """The ```python blocks of ``section`` (a ## heading) of docs/``page``."""
    text = (DOCS / page).read_text()
    body = text.split(f"\n## {section}\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", body, flags=re.DOTALL)


def test_hovercraft_equations_at_a_known_point(examples):
    robot = _example("hovercraft").Hovercraft()
    # p = (1, 2), heading θ = π/2, velocity (0.4, −0.2).
    x = torch.tensor([[1.0, 2.0, math.pi / 2, 0.4, -0.2]])
    torch.testing.assert_close(robot.f(x), torch.tensor([[0.4, -0.2, 0.0, -0.2, 0.1]]))
    B = robot.B(x)[0]
    torch.testing.assert_close(B[:, robot.OMEGA], torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0]))
    # Facing +y, the thrust accelerates v_y only, by F / m.
    torch.testing.assert_close(B[:, robot.F], torch.tensor([0.0, 0.0, 0.0, 0.0, 1.0]))
    heavy = robot.with_params(mass=2.0)
    torch.testing.assert_close(heavy.B(x)[0, robot.VY, robot.F], torch.tensor(0.5))


def test_hovercraft_jacobians_match_finite_differences(examples):
    robot = _example("hovercraft").Hovercraft()
    x = torch.rand(5, robot.n, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    eps = 1e-6
    for fn in (robot.f, robot.B):
        columns = []
        for i in range(robot.n):
            dx = torch.zeros_like(x)
            dx[:, i] = eps
            columns.append((fn(x + dx) - fn(x - dx)) / (2 * eps))
        torch.testing.assert_close(batched_jacobian(fn, x), torch.stack(columns, dim=-1))


def test_hovercraft_passes_the_gym_checker(examples):
    check_env(TrackingGymEnv(_example("hovercraft").Hovercraft()), skip_render_check=True)


def test_own_robot_page_check_runs(examples, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (block,) = _python_blocks("own-robot.md", "Check it")
    exec(compile(block, "docs/own-robot.md", "exec"), {})
    written = sorted(p.name for p in (tmp_path / "eval" / "hovercraft").iterdir())
    assert written == [
        "curve.csv",
        "episodes.csv",
        "steps.csv",
        "tracking.png",
        "trajectory.csv",
    ]


def test_car_feedback_tracks_far_better_than_open_loop(examples):
    module = _example("car_feedback")
    car = make_system("car")
    controller = module.make(car)
    assert isinstance(controller, Controller)
    bank = make_bank(car, "test")
    feedback = score(car, controller, bank)["mauc_mean"]
    open_loop = score(car, OpenLoop(car.m), bank)["mauc_mean"]
    assert feedback < 0.5 * open_loop


def test_car_feedback_refuses_another_system(examples):
    with pytest.raises(ValueError, match="not 'pvtol'"):
        _example("car_feedback").make(make_system("pvtol"))


def test_own_controller_page_scoring_runs(examples, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    first, perturbed, _ = _python_blocks("own-controller.md", "Score it")
    scope: dict[str, object] = {}
    exec(compile(first + perturbed, "docs/own-controller.md", "exec"), scope)
    assert (tmp_path / "eval" / "car-feedback" / "tracking.png").is_file()


def _documented() -> set[str]:
    """The objects the API pages render: every ``::: NAME`` of docs/api/*.md."""
    pages = "\n".join(p.read_text() for p in (DOCS / "api").glob("*.md"))
    return set(re.findall(r"^::: (\S+)$", pages, flags=re.MULTILINE))


def test_every_module_of_the_package_has_an_api_page():
    # A package's page renders its submodules too (show_submodules).
    top_level = {p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__"}
    top_level |= {p.parent.name for p in PACKAGE.glob("*/__init__.py")}
    missing = sorted({f"cac.{name}" for name in top_level} - _documented())
    assert not missing, f"no page in docs/api/ renders {', '.join(missing)}: add one to mkdocs.yml"


def test_the_systems_page_lists_every_module_and_function_of_cac_systems():
    # cac.systems re-exports its classes, so docs/api/systems.md lists its members by name,
    # and a new module or function would otherwise be left out without a warning.
    page = (DOCS / "api" / "systems.md").read_text()
    listed = set(re.findall(r"^ +- (\w+)$", page, flags=re.MULTILINE))
    init = ast.parse((PACKAGE / "systems" / "__init__.py").read_text())
    functions = {n.name for n in init.body if isinstance(n, ast.FunctionDef)}
    modules = {p.stem for p in (PACKAGE / "systems").glob("*.py")} - {"__init__"}
    missing = sorted({n for n in functions | modules if not n.startswith("_")} - listed)
    assert not missing, f"docs/api/systems.md does not list {', '.join(missing)}"


@pytest.fixture
def roles(monkeypatch: pytest.MonkeyPatch) -> ModuleType:
    """docs/sphinx_roles.py, the build's griffe extension (needs the docs extra)."""
    pytest.importorskip("griffe")
    monkeypatch.syspath_prepend(str(DOCS))
    return importlib.import_module("sphinx_roles")


def test_sphinx_roles_become_crossrefs_resolved_by_the_scope(roles):
    def resolve(target: str) -> str:
        return {"f": "cac.systems.base.ControlAffineSystem.f"}.get(target, target)

    text = (
        ":class:`~cac.eval.controllers.Controller`, :meth:`f`, :mod:`cac.runs`, "
        ":func:`the score <cac.eval.scoring.score>`, :class:`!Gone`"
    )
    assert roles.to_markdown(text, resolve) == (
        "[`Controller`][cac.eval.controllers.Controller], "
        "[`f()`][cac.systems.base.ControlAffineSystem.f], [`cac.runs`][cac.runs], "
        "[`the score`][cac.eval.scoring.score], `Gone`"
    )


def test_doctests_and_literal_blocks_become_code_blocks(roles):
    text = "Use::\n\n    cac train\n\n>>> 1 + 1\n2\n\nafter"
    assert roles.to_markdown(text) == (
        "Use:\n\n    cac train\n\n```pycon\n>>> 1 + 1\n2\n```\n\nafter"
    )


def test_symbol_stars_are_escaped_and_emphasis_kept(roles):
    text = "(x, x*, u*ₖ, x̃*) → the *applied* u, ``u*`` in code\n    x* in a code block"
    assert roles.to_markdown(text) == (
        "(x, x\\*, u\\*ₖ, x̃\\*) → the *applied* u, ``u*`` in code\n    x* in a code block"
    )
