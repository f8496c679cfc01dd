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


def _imports(path: Path, module: str):
    """Every module ``path`` imports, absolute: relative imports resolved against ``module``,
    and ``from cac import x`` read as an import of ``cac.x``."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{parent}.{base}" if base else parent
            if base == "cac":
                # ``from cac import __version__`` reads the root package, which every layer may.
                yield from (f"cac.{a.name}" for a in node.names if not a.name.startswith("__"))
            elif node.module is None:  # from . import x: x may be a module
                yield from (f"{base}.{a.name}" for a in node.names)
            else:
                yield base


def _violations(modules):
    found = []
    for module, path in modules:
        if module == "cac":
            continue  # the package root only registers the gymnasium ids and the version
        own = _layer(module)
        for target in _imports(path, module):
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


def test_the_checker_sees_relative_and_root_package_imports(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text(
        "from cac import algos, __version__\nfrom ..algos import loop\nfrom .. import rl\n"
    )
    assert _violations([("cac.eval.bad", bad)]) == [
        "cac.eval.bad (layer 3) imports cac.algos (layer 6)",
        "cac.eval.bad (layer 3) imports cac.algos (layer 6)",
        "cac.eval.bad (layer 3) imports cac.rl (layer 5)",
    ]
