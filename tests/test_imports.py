"""The import graph of rcmqp (every import of every module, function-level ones included): no cycle
between modules, and no module imports from a layer above its own."""

from __future__ import annotations

import ast
from pathlib import Path

import rcmqp

ROOT = Path(rcmqp.__file__).parent

LAYERS = (
    ("rcmqp.exceptions", "rcmqp.extras", "rcmqp.io", "rcmqp.provenance", "rcmqp.formulation.ops",
     "rcmqp.formulation.levels"),
    ("rcmqp.limits",),
    ("rcmqp.model",),
    ("rcmqp.tasks",),
    ("rcmqp.formulation",),
    ("rcmqp.solvers",),
    ("rcmqp.sim",),
    ("rcmqp.runtime",),
    ("rcmqp.app",),
    ("rcmqp.bench",),
    ("rcmqp.cli",),
    ("rcmqp", "rcmqp.__main__"),
)
"""Lowest first; a module belongs to the layer of its longest matching prefix and may import only
from its own layer or lower ones."""

def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Module -> the rcmqp modules it imports (``from pkg import name`` counts pkg.name if it is a module)."""
    modules = {module_name(p): p for p in ROOT.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                edges |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                    base = f"{anchor}.{base}" if base else anchor
                edges.add(base)
                edges |= {f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in modules}
        graph[name] = {e for e in edges if e in modules and e != name}
    return graph


def layer_of(module: str) -> int:
    best, layer = -1, -1
    for i, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, layer = len(prefix), i
    assert layer >= 0, f"{module} is in no layer: add it to LAYERS"
    return layer


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle per strongly connected component of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_graph_sees_every_module_and_its_imports():
    graph = import_graph()
    assert len(graph) > 50
    assert "rcmqp.solvers.registry" in graph["rcmqp.solvers"]
    assert "rcmqp.io" in graph["rcmqp.app.gains"]
    assert "rcmqp.app.robustness" in graph["rcmqp.cli.robustness"]  # from rcmqp.app import robustness


def test_no_import_cycle_between_modules():
    assert cycles(import_graph()) == []


def test_no_import_from_a_higher_layer():
    graph = import_graph()
    upward = {(m, e) for m, edges in graph.items() for e in edges if layer_of(e) > layer_of(m)}
    assert upward == set()
