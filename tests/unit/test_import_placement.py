"""Imports of project modules stand at module top (issue 16, item 5; docs/interfaces.md).

An import inside a function is allowed only where it defers something on purpose, and then it
says so in a comment on its line or in the comment block right above it ("deferred: ...",
"here: ...", "... not at the top ..."). The sources are parsed with ``ast``, nothing is imported.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from smc_hil import REPO_ROOT

#: The packages of this project (pyproject.toml [tool.importlinter] root_packages).
PROJECT = ("bridge", "controller", "fmu_src", "smc_hil", "hil_configs")
#: Where Python of the project lives.
SOURCE_DIRS = ("bridge", "controller", "fmu_src", "smc_hil", "tests", "benchmarks")
#: What a comment says when an import is deferred on purpose.
DEFERRED = re.compile(r"deferred|not at the top|here:", re.IGNORECASE)


def _imported_modules(node: ast.Import | ast.ImportFrom) -> list[str]:
    if isinstance(node, ast.ImportFrom):
        return [] if node.level else [node.module or ""]
    return [alias.name for alias in node.names]


def _is_project(module: str) -> bool:
    return module.split(".")[0] in PROJECT


def _says_deferred(lines: list[str], node: ast.stmt) -> bool:
    """A comment on the statement's lines, or in the comment lines right above it, says why."""
    own = lines[node.lineno - 1:node.end_lineno]
    if any("#" in line and DEFERRED.search(line.split("#", 1)[1]) for line in own):
        return True
    i = node.lineno - 2
    while i >= 0 and lines[i].lstrip().startswith("#"):
        if DEFERRED.search(lines[i]):
            return True
        i -= 1
    return False


def function_level_project_imports(source: str) -> list[tuple[int, str]]:
    """(line, module) of every import of a project module inside a function of ``source``
    that no comment explains."""
    lines = source.splitlines()
    found: list[tuple[int, str]] = []

    def walk(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inside = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if in_function and isinstance(child, (ast.Import, ast.ImportFrom)):
                found.extend((child.lineno, m) for m in _imported_modules(child)
                             if _is_project(m) and not _says_deferred(lines, child))
            walk(child, inside)

    walk(ast.parse(source), False)
    return found


def _python_files() -> list[Path]:
    return sorted(p for d in SOURCE_DIRS for p in (REPO_ROOT / d).rglob("*.py")
                  if "__pycache__" not in p.parts)


def test_no_project_module_is_imported_inside_a_function_without_saying_why():
    offenders = [f"{path.relative_to(REPO_ROOT)}:{line}: import of {module}"
                 for path in _python_files()
                 for line, module in function_level_project_imports(path.read_text(encoding="utf-8"))]
    assert offenders == [], "move to module top, or say in a comment what it defers:\n" + "\n".join(offenders)


def test_the_scan_covers_the_sources():
    names = {str(p.relative_to(REPO_ROOT)) for p in _python_files()}
    assert {"bridge/sim/simulate.py", "smc_hil/cli.py", "tests/conftest.py",
            "controller/laws.py"} <= names


@pytest.mark.parametrize(("source", "expected"), [
    ("def f():\n    from bridge.core import cycle\n", [(2, "bridge.core")]),
    ("def f():\n    import smc_hil.errors\n", [(2, "smc_hil.errors")]),
    ("class C:\n    def m(self):\n        if True:\n            from controller import laws\n",
     [(4, "controller")]),
    ("def f():\n    # a comment that gives no reason\n    from fmu_src import build\n", [(3, "fmu_src")]),
    ("def f():\n    from bridge.sim import ssp  # here: lxml only for SSP\n", []),
    ("def f():\n    # deferred: matplotlib only when a figure is drawn\n    from bridge.analysis import figures\n",
     []),
    ("def f():\n    # Imported here, not at the top: python-control is slow to load\n"
     "    from controller.linear import pid_margins\n", []),
    ("def f():\n    import numpy\n    from . import sibling\n", []),
    ("from bridge.core import cycle\n\ntry:\n    from bridge.can import codec\nexcept ImportError:\n    pass\n", []),
], ids=["from-import", "import", "nested-in-method", "comment-without-reason", "trailing-reason",
        "reason-above", "reason-in-block", "third-party-and-relative", "module-level"])
def test_the_scan_finds_function_level_project_imports(source, expected):
    assert function_level_project_imports(source) == expected
