"""Import a user's object named ``"module:attr"`` (a robot class, a controller factory).

The module is imported from ``sys.path`` and, failing that, from the current directory, as
``python -m`` would: the ``cac`` console script does not put the current directory on the path,
and a user's one-file robot or controller usually sits there. The current directory is appended,
never prepended, so it cannot shadow an installed package; it stays on the path so that the
module's own later imports of its neighbours work.
"""

from __future__ import annotations

import importlib
import os
import sys
from functools import reduce
from types import ModuleType
from typing import Any


def split_spec(spec: str, what: str, form: str) -> tuple[str, str]:
    """``("module", "attr")`` of ``spec``; an error naming ``what`` and the expected ``form``
    (e.g. "a class as module:Class") if it is not of that form."""
    module_name, _, attr = spec.strip().partition(":")
    if not module_name or not attr:
        raise ValueError(f"{what} {spec!r}: name {form}")
    return module_name, attr


def load_object(spec: str, what: str, form: str) -> Any:
    """The object ``spec`` = ``"module:attr"`` names (``attr`` may be dotted: ``Cls.make``).

    Errors are one line naming ``what`` and ``spec``: a module that cannot be imported (with a
    hint about the current directory when the module itself is missing, not one of its own
    imports), or a missing attribute.
    """
    module_name, attr = split_spec(spec, what, form)
    module = _import(spec, module_name, what)
    try:
        return reduce(getattr, attr.split("."), module)
    except AttributeError:
        raise ValueError(f"{what} {spec!r}: module {module_name!r} has no {attr!r}") from None


def _import(spec: str, module_name: str, what: str) -> ModuleType:
    try:
        return _import_with_cwd(module_name)
    except ImportError as e:
        where = "; is it in the current directory or on PYTHONPATH?"
        hint = where if e.name == module_name.split(".")[0] else ""
        raise ValueError(f"{what} {spec!r}: cannot import {module_name!r} ({e}){hint}") from None
    except Exception as e:  # the module itself failed while it was being imported
        raise ValueError(
            f"{what} {spec!r}: importing {module_name} failed ({type(e).__name__}: {e})"
        ) from e


def _import_with_cwd(module_name: str) -> ModuleType:
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        cwd = os.getcwd()
        missing_is_top = e.name == module_name.split(".")[0]
        if not missing_is_top or "" in sys.path or cwd in sys.path:
            raise
        sys.path.append(cwd)
        return importlib.import_module(module_name)
