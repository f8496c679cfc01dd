"""A griffe extension: the package's reST docstrings read as mkdocstrings Markdown.

The docstrings are written for Sphinx readers (``:class:`~cac.eval.controllers.Controller```,
``>>>`` examples, ``::`` literal blocks). Once griffe has loaded the package, this rewrites each
docstring so that mkdocs renders it as intended:

- a role ``:class:`~a.b.C``` becomes the cross-reference ``[`C`][a.b.C]``. A full path stays as
  written; a short name (``:meth:`f```, ``:class:`~RolloutAlgorithm.update```) is resolved, by
  its first component, in the scope of the documented object (its members, its module's names
  and imports, then the enclosing scopes), as Sphinx resolves it against the current module. A
  target found nowhere is left as written, so mkdocs-autorefs reports it and
  ``mkdocs build --strict`` fails on a broken reference;
- ``:role:`!name``` (Sphinx's "no link") renders as code;
- a run of ``>>>`` lines and their output becomes a ``pycon`` code block (Markdown would read
  ``>>>`` as nested quotes);
- a paragraph ending in ``::`` before an indented block ends in ``:`` (the indented block is
  already Markdown's code block);
- the star of a symbol (x*, u*ₖ) is escaped, since Markdown would read two of them in one
  paragraph as emphasis; ``*word*`` stays emphasis.

Loaded by ``mkdocs.yml`` (``extensions: [docs/sphinx_roles.py:SphinxRoles]``).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from typing import Any

import griffe

# :class:`target`, :py:meth:`~target`, :func:`title <target>`: the roles that name Python objects.
ROLE = re.compile(
    r":(?:py:)?(?P<role>class|func|meth|attr|data|mod|obj|exc|const):`(?P<body>[^`]+)`"
)
CALLABLE_ROLES = ("func", "meth")
LITERAL_BLOCK = re.compile(r"::\n(?=\n[ \t])")
# *emphasis*: opened after a non-word character (nor a letter's combining accent), closed
# before one.
EMPHASIS = re.compile(r"(?<![\w\u0300-\u036f*\\])\*(?![\s*]).*?(?<![\s*\\])\*(?![\w*])")
CODE_SPAN = re.compile(r"(`+).*?\1")
# A star after a letter, or after a letter's combining accent (x̃*), marks a symbol.
SYMBOL_STAR = re.compile(r"(?<=[\w\u0300-\u036f])\*(?!\*)")
KEPT = re.compile(f"{CODE_SPAN.pattern}|{EMPHASIS.pattern}")


def role_to_crossref(role: str, body: str, resolve: Callable[[str], str]) -> str:
    """The Markdown cross-reference for the role ``:role:`body```; ``resolve`` maps a target
    to the full path it names (or returns it unchanged)."""
    titled = re.fullmatch(r"(?P<title>.+?)\s*<(?P<target>[^<>]+)>", body.strip())
    if titled:
        title, target = titled["title"], titled["target"]
    else:
        target = body.strip().lstrip("~")
        title = target.rsplit(".", 1)[-1] if body.strip().startswith("~") else target
        if role in CALLABLE_ROLES:
            title += "()"
    if target.startswith("!"):
        return f"`{title.lstrip('!')}`"
    return f"[`{title}`][{resolve(target)}]"


def fence_doctests(text: str) -> str:
    """Wrap each run of ``>>>`` lines, with the output lines after it, in a pycon fence."""
    out: list[str] = []
    fence = ""  # the indented fence of the open block, "" outside one
    for line in text.split("\n"):
        stripped = line.lstrip()
        if not fence and stripped.startswith(">>>"):
            fence = line[: len(line) - len(stripped)] + "```"
            out.append(fence + "pycon")
        elif fence and not stripped:
            out.append(fence)
            fence = ""
        out.append(line)
    if fence:
        out.append(fence)
    return "\n".join(out)


def _escape_line(line: str) -> str:
    out, pos = [], 0
    for kept in KEPT.finditer(line):
        out += [SYMBOL_STAR.sub(r"\\*", line[pos : kept.start()]), kept.group()]
        pos = kept.end()
    return "".join([*out, SYMBOL_STAR.sub(r"\\*", line[pos:])])


def escape_symbol_stars(text: str) -> str:
    """Escape the star of x*, u*ₖ in prose, leaving code, code blocks and ``*emphasis*``."""
    out: list[str] = []
    in_fence = False
    for line in text.split("\n"):
        fence_line = line.lstrip().startswith("```")
        in_fence ^= fence_line
        code = in_fence or fence_line or line.startswith("    ")
        out.append(line if code else _escape_line(line))
    return "\n".join(out)


def to_markdown(docstring: str, resolve: Callable[[str], str] = str) -> str:
    """The Markdown that mkdocstrings renders for the reST-flavoured ``docstring``."""
    text = ROLE.sub(lambda m: role_to_crossref(m["role"], m["body"], resolve), docstring)
    text = LITERAL_BLOCK.sub(":\n", text)
    return escape_symbol_stars(fence_doctests(text))


def _objects(obj: griffe.Object) -> Iterator[griffe.Object]:
    """``obj`` and every object defined under it (aliases are documented where defined)."""
    yield obj
    for member in obj.members.values():
        if not member.is_alias:
            assert isinstance(member, griffe.Object)
            yield from _objects(member)


class SphinxRoles(griffe.Extension):
    """Rewrite every docstring of a loaded package with :func:`to_markdown`."""

    def on_package(self, *, pkg: griffe.Module, loader: griffe.GriffeLoader, **kwargs: Any) -> None:
        modules = loader.modules_collection

        for obj in _objects(pkg):
            if obj.docstring is None:
                continue

            def resolve(target: str, scope: griffe.Object = obj) -> str:
                first, dot, rest = target.partition(".")
                if first in modules.members:
                    return target  # a full path
                try:
                    return scope.resolve(first) + dot + rest
                except griffe.NameResolutionError:
                    return target

            obj.docstring.value = to_markdown(obj.docstring.value, resolve)
