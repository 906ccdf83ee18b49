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
