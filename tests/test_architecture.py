"""The layers of ARCHITECTURE.md, checked on every import in the package (local ones too)."""

import ast
from pathlib import Path

import cac

SRC = Path(cac.__file__).parent

LAYERS = (
    ("cac.io", "cac.checkpoints", "cac.runtime", "cac.rundir", "cac.imports"),
    ("cac.systems",),
    ("cac.sim",),
    ("cac.eval",),
    ("cac.models", "cac.certificates"),
    ("cac.rl", "cac.control"),
    ("cac.algos",),
    ("cac.runs",),
    ("cac.experiments", "cac.deploy", "cac.integrations"),
    ("cac.ros2",),
    ("cac.cli",),
)
"""From the ground up; a module may import its own layer and those below it."""


def _layer(module: str) -> int:
    for rank, prefixes in enumerate(LAYERS):
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return rank
    raise AssertionError(f"{module} belongs to no layer of ARCHITECTURE.md")


def _modules():
    for path in sorted(SRC.rglob("*.py")):
        parts = path.relative_to(SRC.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield ".".join(parts), path


def _imports(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module


def _violations(modules):
    found = []
    for module, path in modules:
        if module == "cac":
            continue  # the package root only registers the gymnasium ids and the version
        own = _layer(module)
        for target in _imports(path):
            # ``from cac import __version__`` reads the root package, which every layer may.
            if target.startswith("cac.") and _layer(target) > own:
                found.append(f"{module} (layer {own}) imports {target} (layer {_layer(target)})")
    return found


def test_every_import_points_down():
    assert _violations(_modules()) == []


def test_every_module_has_a_layer():
    for module, _ in _modules():
        if module != "cac":
            _layer(module)


def test_the_checker_sees_an_upward_import(tmp_path):
    # The check itself can fail: an evaluation module importing the trainer inside a function.
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from cac.algos.loop import Trainer\n")
    assert _violations([("cac.eval.bad", bad)]) == [
        "cac.eval.bad (layer 3) imports cac.algos.loop (layer 6)"
    ]
