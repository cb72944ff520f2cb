"""The layout the design asks for, checked on the source: arrows go pipelines -> pgat_slam and learning ->
live stages, never back; no import cycle; and importing the library loads no heavy library."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "open3d", "gtsam", "rerun")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def module_level_imports(path: Path) -> set[str]:
    """Modules imported when ``path`` is imported: top-level statements, not those inside functions or
    ``if TYPE_CHECKING:`` blocks."""
    tree = ast.parse(path.read_text())
    found: set[str] = set()

    def visit(body) -> None:
        for node in body:
            if isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module)
                found.update(f"{node.module}.{a.name}" for a in node.names)  # `from pkg import submodule`
            elif isinstance(node, ast.If) and not (isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"):
                visit(node.body)
                visit(node.orelse)
            elif isinstance(node, ast.Try):
                visit(node.body)

    visit(tree.body)
    return found


def all_imports(path: Path) -> set[str]:
    """Every module named in an import anywhere in the file (functions included)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module)
    return found


LIBRARY = sorted((REPO / "pgat_slam").rglob("*.py"))
LIVE = [p for p in LIBRARY if "learning" not in p.relative_to(REPO / "pgat_slam").parts]


def test_the_library_never_imports_the_pipelines():
    offenders = {module_name(p): sorted(m for m in all_imports(p) if m.split(".")[0] in ("pipelines", "benchmarks"))
                 for p in LIBRARY}
    assert not {k: v for k, v in offenders.items() if v}


def test_live_stages_never_import_the_learning_side():
    offenders = {module_name(p): sorted(m for m in all_imports(p) if m.startswith("pgat_slam.learning")) for p in LIVE}
    assert not {k: v for k, v in offenders.items() if v}


def test_no_import_cycle_among_library_modules():
    modules = {module_name(p): p for p in LIBRARY}

    def edges(name: str) -> set[str]:
        out = set()
        for m in module_level_imports(modules[name]):
            while m and m not in modules:  # `pgat_slam.x.Name` -> module `pgat_slam.x`
                m = m.rpartition(".")[0]
            if m and m != name and m != "pgat_slam":
                out.add(m)
        return out

    graph = {name: edges(name) for name in modules}
    done: set[str] = set()

    def walk(name: str, path: list[str]) -> None:
        for nxt in sorted(graph[name]):
            if nxt in path or nxt == name:
                pytest.fail("import cycle: " + " -> ".join([*path[path.index(nxt):], name, nxt] if nxt in path else [name, nxt]))
            if nxt not in done:
                walk(nxt, [*path, name])
        done.add(name)

    for name in sorted(graph):
        if name not in done:
            walk(name, [])


def _loaded_after(statement: str) -> list[str]:
    code = f"import sys; {statement}; print(' '.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.split()


@pytest.mark.parametrize("statement", ["import pgat_slam", "from pgat_slam import Config, LoopCloser",
                                       "from pgat_slam.learning.settings import LearningConfig"])
def test_importing_the_library_loads_no_heavy_library(statement):
    loaded = _loaded_after(statement)
    assert not [m for m in loaded if m.split(".")[0] in HEAVY]


def test_importtime_of_import_pgat_slam_shows_no_heavy_library():
    out = subprocess.run([sys.executable, "-X", "importtime", "-c", "import pgat_slam"], cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    imported = [line.rsplit("|", 1)[-1].strip() for line in out.stderr.splitlines() if line.startswith("import time:")]
    assert "pgat_slam" in imported and not [m for m in imported if m.split(".")[0] in HEAVY]


def test_a_stage_loads_its_library_when_used():
    loaded = _loaded_after("from pgat_slam.graph import PoseGraph, GraphConfig; PoseGraph(GraphConfig())")
    assert "gtsam" in loaded
