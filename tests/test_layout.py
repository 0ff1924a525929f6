"""The package's shape: no import cycles, nothing private used across modules, small modules and functions.

These read the source (``ast``), import nothing of the package, and take well under a second.
A module or function may be longer than the limit when its docstring says why, in a sentence
that starts with "Long because".
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "coexos_id"
MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 80
EXCUSE = "Long because"


def _modules() -> dict[str, Path]:
    out = {}
    for f in sorted(PACKAGE.rglob("*.py")):
        parts = f.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = f
    return out


MODULES = _modules()
TREES = {name: ast.parse(f.read_text(), str(f)) for name, f in MODULES.items()}


def _imports(name: str) -> set[str]:
    """Modules of the package that ``name`` imports anywhere (top level or inside functions)."""
    out = set()
    for node in ast.walk(TREES[name]):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("coexos_id"):
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                out.add(sub if sub in MODULES else node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("coexos_id"))
    return {m for m in out if m in MODULES and m != name}


def test_no_import_cycles():
    graph = {m: _imports(m) for m in MODULES}
    state: dict[str, int] = {}
    cycles = []

    def visit(m, path):
        state[m] = 1
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                cycles.append(" -> ".join(path[path.index(d):] + [d]))
            elif d not in state:
                visit(d, path + [d])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [m])
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def _module_aliases(tree: ast.AST) -> set[str]:
    """Local names bound to modules of the package (``from coexos_id.x import y [as z]``, ``import ... as``)."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("coexos_id"):
            names.update(a.asname or a.name for a in node.names if f"{node.module}.{a.name}" in MODULES)
        elif isinstance(node, ast.Import):
            names.update(a.asname for a in node.names if a.name.startswith("coexos_id") and a.asname)
    return names


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def test_nothing_private_is_used_across_modules():
    uses = []
    for name, tree in TREES.items():
        aliases = _module_aliases(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("coexos_id"):
                uses += [f"{name}: from {node.module} import {a.name}" for a in node.names if _private(a.name)]
            elif (isinstance(node, ast.Attribute) and _private(node.attr) and isinstance(node.value, ast.Name)
                  and node.value.id in aliases):
                uses.append(f"{name}: {node.value.id}.{node.attr}")
    assert not uses, "private names used across modules:\n" + "\n".join(sorted(set(uses)))


def _excused(node) -> bool:
    doc = ast.get_docstring(node) or ""
    return EXCUSE in doc


@pytest.mark.parametrize("name", sorted(MODULES))
def test_modules_are_small(name):
    lines = MODULES[name].read_text().count("\n")
    assert lines <= MAX_MODULE_LINES or _excused(TREES[name]), (
        f"{MODULES[name].relative_to(ROOT)} has {lines} lines (> {MAX_MODULE_LINES}): split it by idea, "
        f"or say why in its docstring ('{EXCUSE} ...')")


def test_functions_are_short():
    long = []
    for name, tree in TREES.items():
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES and not _excused(node):
                    long.append(f"{MODULES[name].relative_to(ROOT)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, (f"functions over {MAX_FUNCTION_LINES} lines without '{EXCUSE}' in their docstring:\n"
                      + "\n".join(long))
