"""The package's structure: the layers contract holds (``lint-imports``, also run by .ci/run)
and no package's modules import each other in a circle."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

grimp = pytest.importorskip("grimp")

ROOT = Path(__file__).resolve().parents[1]


def _cycles() -> list[list[str]]:
    """The strongly connected groups (more than one module) among the direct submodules of each
    package, every import at run time counted (function-local ones too: a circle hidden inside a
    function is still a circle; imports under ``TYPE_CHECKING`` are annotations only)."""
    graph = grimp.build_graph("ssp_gym", exclude_type_checking_imports=True)
    modules = sorted(graph.modules)
    packages = {m.rsplit(".", 1)[0] for m in modules if "." in m}
    out = []
    for pkg in sorted(packages):
        sub = [m for m in modules if m.rsplit(".", 1)[0] == pkg if "." in m]
        edges = {m: {n for n in sub if n != m and graph.direct_import_exists(importer=m,
                                                                           imported=n)}
                 for m in sub}
        out.extend(_strongly_connected(edges))
    return out


def _strongly_connected(edges: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's algorithm; the components of more than one node."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in edges:
        if v not in index:
            visit(v)
    return found


def test_no_import_circle_inside_a_package() -> None:
    assert _cycles() == []


def test_strongly_connected_finds_a_circle() -> None:
    edges = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _strongly_connected(edges) == [["a", "b", "c"]]


@pytest.mark.skipif(shutil.which("lint-imports") is None, reason="import-linter not installed")
def test_layers_contract_holds() -> None:
    out = subprocess.run(["lint-imports"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-3000:]


def _local_import_groups(path: Path) -> list[tuple[int, list[str]]]:
    """Each function's import statements, grouped where they stand together (at most one line
    apart), with the group's own lines and the two lines above it."""
    import ast

    src = path.read_text().splitlines()
    out = []
    for node in ast.walk(ast.parse("\n".join(src))):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        stack, imports = list(node.body), []
        while stack:
            s = stack.pop()
            if isinstance(s, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                continue  # a nested function is visited on its own
            if isinstance(s, (ast.Import, ast.ImportFrom)):
                imports.append(s)
                continue
            for name in ("body", "orelse", "finalbody", "handlers"):
                stack.extend(getattr(s, name, None) or [])
        groups: list[list[ast.stmt]] = []
        for s in sorted(imports, key=lambda s: s.lineno):
            if groups and s.lineno - (groups[-1][-1].end_lineno or s.lineno) <= 2:
                groups[-1].append(s)
            else:
                groups.append([s])
        for g in groups:
            first, last = g[0].lineno, g[-1].end_lineno or g[-1].lineno
            out.append((first, src[max(0, first - 3):last]))
    return out


def test_every_function_local_import_says_it_is_there_for_start_up_time() -> None:
    """An import inside a function must say why it is not at the top: start-up time (a heavy
    dependency loaded on first use). Import circles are not a reason (the layers contract and
    the test above forbid them), and a light import belongs at the top."""
    missing = [f"{path.relative_to(ROOT)}:{line}"
               for path in sorted((ROOT / "ssp_gym").rglob("*.py"))
               for line, text in _local_import_groups(path)
               if not any("#" in t and "start-up" in t for t in text)]
    assert not missing, f"function-local imports without a start-up comment: {missing}"
