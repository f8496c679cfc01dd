"""Outside controllers named ``module:factory``: scored like any controller, clear errors."""

import json
import os
import re
import sys
import textwrap
from pathlib import Path

import pandas as pd
import pytest

from cac.cli import main
from cac.eval.banks import make_bank
from cac.eval.controllers import CheckedController, OpenLoop, make_controller
from cac.eval.harness import evaluate
from cac.systems import make_system

README = Path(__file__).parents[1] / "README.md"


@pytest.fixture
def module_dir(tmp_path, monkeypatch):
    """A directory to write controller modules into, importable for this test only."""
    folder = tmp_path / "modules"
    folder.mkdir()
    monkeypatch.setattr(sys, "path", [*sys.path, str(folder)])
    yield folder
    for name, module in list(sys.modules.items()):
        if str(getattr(module, "__file__", "")).startswith(str(folder)):
            del sys.modules[name]


def _readme_block(first_line: str) -> str:
    """The README's Python block that starts with ``first_line``."""
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.DOTALL)
    (block,) = [b for b in blocks if b.startswith(first_line)]
    return block


def test_readme_law_from_the_command_line_scores_as_in_python(module_dir, tmp_path, capsys):
    (module_dir / "car_law.py").write_text(_readme_block("# car_law.py"))
    out = tmp_path / "out"
    argv = ["simulate", "--system", "car", "--controller", "car_law:make", "--out", str(out)]
    assert main([*argv, "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)

    import car_law

    car = make_system("car")
    bank = make_bank(car, "test")
    in_python = evaluate(car, car_law.make(car), bank)
    assert summary["mauc_mean"] == in_python.mauc_mean
    assert summary["mauc_ci95"] == in_python.mauc_ci95
    # The law does track: it beats the reference control alone by far.
    assert summary["mauc_mean"] < 0.5 * evaluate(car, OpenLoop(car.m), bank).mauc_mean
    assert summary["controller"] == "car_law:make" and summary["episodes"] == bank.episodes
    assert json.loads((out / "summary.json").read_text()) == summary
    episodes = pd.read_csv(out / "episodes.csv")
    assert episodes["mauc"].mean() == pytest.approx(summary["mauc_mean"])
    assert (out / "steps.csv").stat().st_size > 0
    assert (out / "tracking.png").read_bytes()[:4] == b"\x89PNG"
    # The README quotes the figure this law reaches.
    assert f"MAUC {summary['mauc_mean']:.3f} ± {summary['mauc_ci95']:.3f}" in README.read_text()


def test_a_module_in_the_current_directory_is_found_off_the_path(tmp_path, monkeypatch):
    # The ``cac`` console script has neither "" nor the current directory on sys.path.
    here = tmp_path / "here"
    here.mkdir()
    (here / "here_law.py").write_text(
        "import torch\n\ndef make(system):\n"
        "    return lambda obs: torch.zeros(obs.x.shape[0], system.m)\n"
    )
    monkeypatch.chdir(here)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", os.getcwd())])
    monkeypatch.delitem(sys.modules, "here_law", raising=False)
    controller = make_controller("here_law:make", make_system("turtlebot"))
    assert isinstance(controller, CheckedController)
    assert sys.path[-1] == str(here)
    del sys.modules["here_law"]


BAD = {
    "missing_attr": ("", "module 'bad_mod' has no 'make'"),
    "not_callable": ("make = 3", "make is of type int, not a factory"),
    "no_argument": ("def make():\n    pass", "the factory must take one argument, the system"),
    "returns_none": ("def make(system):\n    return None", "returned NoneType, not a controller"),
    "wrong_shape": (
        "def make(system):\n    return lambda obs: torch.zeros(obs.x.shape[0], 3)",
        "returned δu of shape (1000, 3); expected (1000, 2)",
    ),
    "wrong_dtype": (
        "def make(system):\n"
        "    return lambda obs: torch.zeros(obs.x.shape[0], 2, dtype=torch.float64)",
        "returned δu of dtype torch.float64; expected torch.float32",
    ),
    "not_finite": (
        "def make(system):\n"
        "    def control(obs):\n"
        "        du = torch.zeros(obs.x.shape[0], 2)\n"
        "        du[3, 1] = float('nan')\n"
        "        return du\n"
        "    return control",
        "returned a non-finite δu in row(s) [3] of its first batch",
    ),
    "numpy": (
        "def make(system):\n    return lambda obs: obs.x[:, :2].numpy()",
        "returned ndarray, not a Tensor",
    ),
    "missing_dependency": ("import not_installed_anywhere", "No module named 'not_installed"),
}


@pytest.mark.parametrize("case", BAD)
def test_a_wrong_outside_controller_is_a_one_line_error_naming_it(
    case, module_dir, tmp_path, capsys
):
    body, message = BAD[case]
    (module_dir / "bad_mod.py").write_text("import torch\n" + textwrap.dedent(body) + "\n")
    argv = ["simulate", "--system", "car", "--controller", "bad_mod:make"]
    assert main([*argv, "--out", str(tmp_path / "out"), "--json"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0, err
    assert "'bad_mod:make'" in err and message in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("no_such_module_xyz:make", "cannot import 'no_such_module_xyz'"),
        ("nomodule:", "name an outside controller as module:factory"),
        (":make", "name an outside controller as module:factory"),
    ],
)
def test_a_wrong_controller_spec_is_a_one_line_error(spec, message, tmp_path, capsys):
    argv = ["simulate", "--system", "car", "--controller", spec, "--out", str(tmp_path / "out")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and f"controller {spec!r}" in err and message in err, err


def test_diagnostics_of_an_outside_controller_reach_the_summary(module_dir, tmp_path, capsys):
    (module_dir / "counting.py").write_text(
        textwrap.dedent(
            """
            import torch

            class Counting:
                def __init__(self, system):
                    self.m, self.calls = system.m, 0

                def __call__(self, obs):
                    self.calls += 1
                    return torch.zeros(obs.x.shape[0], self.m)

                def diagnostics(self):
                    return {"controller_calls": self.calls}
            """
        )
    )
    argv = ["simulate", "--system", "turtlebot", "--controller", "counting:Counting"]
    assert main([*argv, "--bank", "validation", "--out", str(tmp_path / "out"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["controller_calls"] > 0
