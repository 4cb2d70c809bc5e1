"""The import rules the code is laid out by, read from the import graph (grimp, every import
statement, those inside functions included):

- ``pipeline`` imports neither ``server`` nor ``hardware``; ``hardware`` never imports
  ``server``;
- inside ``server``, routers (``server.api``) use services (``server.services``), which use
  the store (``server.store``), never back;
- no module takes a private name (``_x``) from another module;
- no import cycle, between any two modules of the three packages.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import grimp
import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "hardware", "server")


@pytest.fixture(scope="module")
def graph() -> grimp.ImportGraph:
    return grimp.build_graph(*PACKAGES, cache_dir=None)


def _routes(graph: grimp.ImportGraph, layers: tuple[str, ...]) -> list[str]:
    illegal = graph.find_illegal_dependencies_for_layers(layers=layers)
    return sorted(
        f"{d.importer} -> {d.imported}: " + "; ".join(" -> ".join(r.chain) for r in d.routes)
        for d in illegal
    )


@pytest.mark.parametrize(
    "layers",
    [("server", "hardware", "pipeline"), ("server.api", "server.services", "server.store")],
    ids=["server-hardware-pipeline", "api-services-store"],
)
def test_dependencies_point_down_the_layers(
    graph: grimp.ImportGraph, layers: tuple[str, ...]
) -> None:
    assert _routes(graph, layers) == []


def strongly_connected(edges: dict[str, set[str]]) -> Iterator[list[str]]:
    """The import graph's cycles, as its strongly connected components of more than one
    module (Tarjan's algorithm, iterative: the graph is deep enough to overflow recursion)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    counter = 0
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        yield sorted(component)
            elif child not in index:
                index[child] = low[child] = counter
                counter += 1
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(sorted(edges.get(child, ())))))
            elif child in on_stack:
                low[node] = min(low[node], index[child])


def test_strongly_connected_finds_a_cycle_and_only_cycles() -> None:
    edges = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert list(strongly_connected(edges)) == [["a", "b", "c"]]
    assert list(strongly_connected({"a": {"b"}, "b": set()})) == []


def test_no_import_cycle(graph: grimp.ImportGraph) -> None:
    edges = {m: graph.find_modules_directly_imported_by(m) for m in graph.modules}
    # A package's __init__ importing its own modules is not a cycle with them: grimp records
    # a module's import of its parent package (``from . import x`` resolves through it).
    for module, imported in edges.items():
        edges[module] = {m for m in imported if not module.startswith(m + ".")}
    assert list(strongly_connected(edges)) == []


def _private_imports(path: Path) -> Iterator[str]:
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            if node.module.split(".")[0] not in PACKAGES:
                continue
            for alias in node.names:
                if alias.name.startswith("_") and not alias.name.startswith("__"):
                    yield f"{path.relative_to(REPO)}:{node.lineno}: {node.module}.{alias.name}"


def test_no_private_name_crosses_a_module() -> None:
    found = [
        hit
        for pkg in PACKAGES
        for p in sorted((REPO / pkg).rglob("*.py"))
        for hit in _private_imports(p)
    ]
    assert found == []


MAX_LINES = 450
LONG_BECAUSE = "Long because"


def test_a_long_module_says_why() -> None:
    """A module over :data:`MAX_LINES` lines says why in its docstring (a paragraph that
    starts "Long because")."""
    long_ = []
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            text = path.read_text()
            if text.count("\n") > MAX_LINES and LONG_BECAUSE not in (
                ast.get_docstring(ast.parse(text)) or ""
            ):
                long_.append(f"{path.relative_to(REPO)}: {text.count(chr(10))} lines")
    assert long_ == []
