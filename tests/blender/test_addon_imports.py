"""The add-on's import graph, read from its source (no Blender needed): no module of
``addon/`` imports one that imports it back, directly or round a circle; function-level
imports count too.  (Which way the add-on and the backend import each other:
``tests/test_layers.py``.)"""
from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
ADDON = REPO / "addon"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path):
    """The absolute name of every module ``path`` imports (function-level imports too),
    relative names resolved against the repository root (the package); ``from . import
    sync`` gives both the package and ``sync`` in it."""
    name = _module_name(path)
    package = (name if path.name == "__init__.py" else name.rpartition(".")[0]).split(".")
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and not node.level:
            yield node.module
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - (node.level - 1)] + ([node.module] if node.module else [])
            yield ".".join(base)
            yield from (".".join(base + [alias.name]) for alias in node.names)


def _addon_graph() -> dict[str, set[str]]:
    modules = {_module_name(p): p for p in ADDON.rglob("*.py")}
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        for target in _imports(path):
            if target in modules and target != name and not name.startswith(target + "."):
                graph[name].add(target)
    return graph


def _cycle(graph):
    """One import circle of ``graph`` as a list of modules, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_the_cycle_finder_finds_a_circle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_addon_modules_import_in_no_circle():
    graph = _addon_graph()
    assert "addon.sync" in graph and "addon.operators.scene" in graph
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))
