"""The layout of the packages: the import graph of bivo_jax, planners and sweeps has no cycle.

The graph is read from the sources (no module is imported): an edge for every import
statement, at module level or inside a function (a deferred import still makes the two
modules depend on each other), and an edge to a package's `__init__` where a module
imports from another package (Python runs it first).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("bivo_jax", "planners", "sweeps")
# What the jitted simulator (`bivo_jax.core`, `bivo_jax.batch`) may import besides itself:
# host-side data only (no OMPL, pandas, files, planners or oracle).
SIMULATOR_IMPORTS = {"bivo_jax.params", "bivo_jax.tasks", "bivo_jax.status"}


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(root: Path, packages=PACKAGES) -> dict[str, set[str]]:
    """module -> the modules of `packages` it imports."""
    paths = {module_name(p, root): p for pkg in packages for p in sorted((root / pkg).rglob("*.py"))}

    def resolve(name: str) -> str | None:
        while name and name not in paths:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for name, path in paths.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                targets.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(parts + ([node.module] if node.module else []))
                # `from pkg import mod` imports the module pkg.mod; `from mod import name`, mod
                targets.update(f"{base}.{a.name}" if f"{base}.{a.name}" in paths else base for a in node.names)
        edges = set()
        for target in filter(None, map(resolve, targets)):
            if target != name:
                edges.add(target)
            top = target.split(".")[0]
            if top != name.split(".")[0] and top != target:
                edges.add(top)  # importing pkg.mod from outside pkg runs pkg/__init__ first
        graph[name] = edges
    return graph


def cycles(graph: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(component)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_graph_reader_sees_deferred_relative_and_package_imports(tmp_path):
    """The reader on a made-up tree: a cycle through a function-level relative import and
    one through another package's `__init__` are found; imports of outside modules are not edges."""
    files = {
        "a/__init__.py": "from a.x import f\n",
        "a/x.py": "import numpy\n\ndef f():\n    from . import y\n",
        "a/y.py": "from .x import f\nfrom b.z import g\n",
        "b/__init__.py": "",
        "b/z.py": "def g():\n    from a import x\n",
        "b/w.py": "from b import z\n",
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    graph = import_graph(tmp_path, ("a", "b"))
    assert graph["a.x"] == {"a.y"} and graph["a.y"] == {"a.x", "b.z", "b"} and graph["b.w"] == {"b.z"}
    assert graph["b.z"] == {"a.x", "a"} and graph["a"] == {"a.x"}
    assert sorted(map(sorted, cycles(graph))) == [["a", "a.x", "a.y", "b.z"]]


def test_the_packages_import_no_module_that_imports_them_back():
    graph = import_graph(ROOT)
    assert {"bivo_jax.runner", "planners.batch", "sweeps.runner"} <= set(graph)  # the sources were read
    assert "bivo_jax.scene" in graph["planners.cache"] and "bivo_jax" in graph["planners.cache"]
    assert [sorted(c) for c in cycles(graph)] == []


def test_the_simulator_imports_no_host_only_module():
    """`bivo_jax.core` never imports the batch layer; neither imports a host-only module."""
    graph = import_graph(ROOT)
    core = {m for m in graph if m.startswith("bivo_jax.core")}
    batch = {m for m in graph if m.startswith("bivo_jax.batch")}
    assert "bivo_jax.core.step" in core and "bivo_jax.batch.loop" in batch
    for m in core:
        assert graph[m] <= core | SIMULATOR_IMPORTS, m
    for m in batch:
        assert graph[m] <= core | batch | SIMULATOR_IMPORTS, m
