"""The layers point one way (docs/DESIGN.md §2): the import graph of service/ and clients/, built from
the source with ast (deferred imports inside functions included), has no circle and no arrow to a higher layer,
and the engine (service/core) imports nothing but itself, the standard library, numpy, torch and cv2."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
PACKAGES = ("service", "clients")

LAYERS: dict[str, int] = {
    "service": 0,  # the package's own __init__ (its version); its modules are listed one by one
    "service.core": 0,
    "service.backends": 1,
    "service.cache": 1,
    "service.imaging": 1,
    "service.logs": 1,
    "service.observability": 1,
    "service.pool": 1,
    "service.runtime": 1,
    "service.settings": 1,
    "service.synthetic": 1,
    "service.engine": 2,
    "service.serving": 3,
    "service.api": 4,
    "service.app": 5,
    "service.server": 6,
    # Programs around the service: benchmarks, the command line, the clients.
    "service.bench": 7,
    "service.tour": 7,
    "service.cli": 7,
    "clients": 7,
}
"""Each module's layer, by its longest listed prefix; a module may import its own layer or lower ones only."""

CORE_THIRD_PARTY = {"numpy", "torch", "cv2"}

Graph = dict[str, set[str]]


def _modules() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def _imported_names(module: str, path: Path) -> set[str]:
    """Every dotted name ``module`` imports, ``from a import b`` as ``a.b`` (b may be a submodule)."""
    names = set()
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([node.module] if node.module else []))
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)
    return names


def _graph() -> tuple[Graph, dict[str, set[str]]]:
    """The edges between our modules, and each module's outside top-level imports."""
    modules = _modules()
    edges: Graph = {}
    outside: dict[str, set[str]] = {}
    for module, path in modules.items():
        names = _imported_names(module, path)
        targets = set()
        for name in names:
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if name:
                targets.add(name)
        edges[module] = targets - {module}
        outside[module] = {name.split(".")[0] for name in names} - set(PACKAGES)
    return edges, outside


def _layer(module: str) -> int:
    if module in LAYERS:
        return LAYERS[module]
    prefixes = [p for p in LAYERS if module.startswith(p + ".") and p != "service"]
    if not prefixes:
        raise AssertionError(f"{module} is in no layer: add it to LAYERS")
    return LAYERS[max(prefixes, key=len)]


def _cycles(edges: Graph) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each a circle of imports."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for target in sorted(edges[node]):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(edges):
        if node not in index:
            visit(node)
    return found


@pytest.fixture(scope="module")
def graph() -> tuple[Graph, dict[str, set[str]]]:
    return _graph()


def test_the_graph_is_built_from_the_source(graph: tuple[Graph, dict[str, set[str]]]) -> None:
    edges, _ = graph
    # Known arrows: `from a.b import c` at the top of a module, and a deferred import inside a function.
    assert "service.core.camera" in edges["service.core.planner"]
    assert "service.app" in edges["service.server"]
    assert "clients.sim.evaluate" in edges["service.cli"]


def test_no_import_circles(graph: tuple[Graph, dict[str, set[str]]]) -> None:
    assert _cycles(graph[0]) == []


def test_no_upward_arrows(graph: tuple[Graph, dict[str, set[str]]]) -> None:
    edges, _ = graph
    upward = sorted(
        f"{source} -> {target}"
        for source, targets in edges.items()
        for target in targets
        if _layer(target) > _layer(source)
    )
    assert upward == []


def test_the_engine_imports_only_itself_numpy_torch_and_cv2(graph: tuple[Graph, dict[str, set[str]]]) -> None:
    edges, outside = graph
    core = [module for module in edges if module.startswith("service.core")]
    assert core
    ours = {f"{m} -> {t}" for m in core for t in edges[m] if not t.startswith("service.core")}
    theirs = {f"{m} -> {name}" for m in core for name in outside[m] - CORE_THIRD_PARTY - sys.stdlib_module_names}
    assert ours | theirs == set()


def test_the_checks_catch_a_circle_and_an_upward_arrow() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _layer("service.serving.feed") < _layer("service.api.dashboard_schemas")
    with pytest.raises(AssertionError, match="no layer"):
        _layer("service.unlisted")
