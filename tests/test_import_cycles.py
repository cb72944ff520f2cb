"""No import cycle among the modules of pgat_slam/, pipelines/ and benchmarks/, counting every import in a file:
top-level ones and those inside functions (tests/test_layout.py reads top-level imports only, so a cycle tied by
an import inside a function passes there). Imports under ``if TYPE_CHECKING:`` are left out: they never run.

``from pgat_slam.x import y`` is an edge to module ``pgat_slam.x``, and to ``pgat_slam.x.y`` when that is a
module; relative imports are resolved against the importing module's package."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("pgat_slam", "pipelines", "benchmarks")

# Cycles that need a file this change may not edit, each with the file where the fix belongs. A cycle is
# named by its sorted module list. Empty it as they are fixed.
KNOWN_CYCLES: dict[tuple[str, ...], str] = {}  # cycles waiting for a fix, each with the file to change


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def source_files() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((REPO / pkg).rglob("*.py"))}


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    """ids of the nodes inside ``if TYPE_CHECKING:`` (or ``typing.TYPE_CHECKING``) bodies."""
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            t = node.test
            name = t.id if isinstance(t, ast.Name) else t.attr if isinstance(t, ast.Attribute) else None
            if name == "TYPE_CHECKING":
                for stmt in node.body:
                    skip.update(id(n) for n in ast.walk(stmt))
    return skip


def imported_modules(name: str, path: Path, modules: set[str]) -> set[str]:
    """The project modules ``path`` (module ``name``) imports anywhere in its source."""
    tree = ast.parse(path.read_text(), filename=str(path))
    skip = _type_checking_nodes(tree)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    targets: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            targets.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                mod = ".".join([*base, node.module] if node.module else base)
            else:
                mod = node.module or ""
            targets.add(mod)
            targets.update(f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in modules)
    out = set()
    for m in targets:
        while m and m not in modules:  # `import pgat_slam.x.Name` style references -> the module `pgat_slam.x`
            m = m.rpartition(".")[0]
        if m and m != name:
            out.add(m)
    return out


def import_graph() -> dict[str, set[str]]:
    files = source_files()
    names = set(files)
    return {name: imported_modules(name, path, names) for name, path in files.items()}


def cycles(graph: dict[str, set[str]]) -> list[tuple[str, ...]]:
    """The strongly connected components with more than one module (Tarjan), each as a sorted tuple.

    A package's ``__init__`` importing its own submodules is not a cycle by itself: the edge from a submodule to
    its package (``from pgat_slam import x`` resolves to ``pgat_slam.x``, not to ``pgat_slam``) is what would close
    one, and that is counted like any other edge."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[tuple[str, ...]] = []
    counter = [0]

    def strongconnect(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in graph:
                continue
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(tuple(sorted(comp)))

    import sys

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10 * len(graph) + 100))
    try:
        for v in sorted(graph):
            if v not in index:
                strongconnect(v)
    finally:
        sys.setrecursionlimit(limit)
    return sorted(found)


def _describe(comp: tuple[str, ...], graph: dict[str, set[str]]) -> str:
    inside = set(comp)
    return "; ".join(f"{m} -> {', '.join(sorted(graph[m] & inside))}" for m in comp)


def test_no_import_cycle_counting_imports_inside_functions():
    graph = import_graph()
    found = cycles(graph)
    new = [c for c in found if c not in KNOWN_CYCLES]
    assert not new, "import cycles (modules -> the modules of the cycle they import):\n" + "\n".join(
        _describe(c, graph) for c in new)


def test_the_known_exceptions_are_still_cycles():
    """A known exception that no longer is a cycle is removed from the list, so the list cannot hide a new one."""
    found = set(cycles(import_graph()))
    assert not [c for c in KNOWN_CYCLES if c not in found]


def test_the_checker_sees_a_cycle_tied_inside_a_function(tmp_path):
    a = tmp_path / "a.py"
    b = tmp_path / "b.py"
    a.write_text("import b\n")
    b.write_text("def f():\n    from a import g\n    return g\n")
    names = {"a", "b"}
    graph = {"a": imported_modules("a", a, names), "b": imported_modules("b", b, names)}
    assert cycles(graph) == [("a", "b")]
    c = tmp_path / "c.py"
    c.write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import a\n")
    assert imported_modules("c", c, {"a", "c"}) == set()
