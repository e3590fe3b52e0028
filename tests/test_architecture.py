"""The layering of the code, read statically from the import statements (nothing is imported).

engine/ defines its ports and depends on no device, server or command line; drivers/ implement the ports; server/
serves an engine it is handed; endoscan/ (the composition root) wires them together. No module and no package may
depend on itself through others: each cycle found is reported with its path.

Imports under `if TYPE_CHECKING:` count like any other: they do not run, but a module that needs another's types
for its annotations depends on it all the same, and a cycle through annotations is a cycle in the design.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("engine", "drivers", "server", "endoscan")


@dataclass(frozen=True)
class Module:
    name: str
    path: Path

    @property
    def is_package(self) -> bool:
        return self.path.name == "__init__.py"

    @property
    def package(self) -> str:
        """The package the module is in (a package's __init__ is its own)."""
        return self.name if self.is_package else self.name.rpartition(".")[0]


@cache
def modules() -> dict[str, Module]:
    found: dict[str, Module] = {}
    for top in PACKAGES:
        for path in sorted((REPO / top).rglob("*.py")):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = Module(".".join(parts), path)
    return found


def _import_nodes(node: ast.AST) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement, at any depth: lazy imports in functions and TYPE_CHECKING blocks count."""
    for child in ast.walk(node):
        if isinstance(child, (ast.Import, ast.ImportFrom)):
            yield child


def _imported_names(module: Module, node: ast.Import | ast.ImportFrom) -> list[str]:
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if node.level:
        base = module.name.split(".") if module.is_package else module.name.split(".")[:-1]
        base = base[: len(base) - node.level + 1]
        source = ".".join(base + ([node.module] if node.module else []))
    else:
        source = node.module or ""
    # `from package import module` imports the module; `from module import name` only the module.
    return [source] + [f"{source}.{alias.name}" for alias in node.names]


@cache
def module_graph() -> dict[str, frozenset[str]]:
    """module -> the project modules it imports."""
    known = modules()
    graph: dict[str, frozenset[str]] = {}
    for name, module in known.items():
        tree = ast.parse(module.path.read_text(encoding="utf-8"), filename=str(module.path))
        targets = {target for node in _import_nodes(tree) for target in _imported_names(module, node)}
        graph[name] = frozenset(target for target in targets if target in known and target != name)
    return graph


def package_graph(package_of: dict[str, str]) -> dict[str, frozenset[str]]:
    edges: dict[str, set[str]] = {package: set() for package in package_of.values()}
    for name, targets in module_graph().items():
        for target in targets:
            if package_of[name] != package_of[target]:
                edges[package_of[name]].add(package_of[target])
    return {package: frozenset(targets) for package, targets in edges.items()}


def find_cycle(graph: dict[str, frozenset[str]]) -> list[str] | None:
    """One cycle of the graph as a path [a, b, ..., a], or None (depth-first search, in sorted order)."""
    state: dict[str, str] = {}
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = "open"
        path.append(node)
        for target in sorted(graph[node]):
            if state.get(target) == "open":
                return path[path.index(target) :] + [target]
            if target not in state:
                cycle = visit(target)
                if cycle is not None:
                    return cycle
        state[node] = "done"
        path.pop()
        return None

    for start in sorted(graph):
        if start not in state:
            cycle = visit(start)
            if cycle is not None:
                return cycle
    return None


def imports_from(importer: str, imported: tuple[str, ...]) -> list[str]:
    """The imports "module -> target" from the package importer into any of the packages imported."""

    def within(name: str, package: str) -> bool:
        return name == package or name.startswith(package + ".")

    return sorted(
        f"{name} -> {target}"
        for name, targets in module_graph().items()
        if within(name, importer)
        for target in targets
        if any(within(target, package) for package in imported)
    )


def test_the_walk_sees_the_project() -> None:
    graph = module_graph()
    assert "engine.ports" in graph["engine.engine"]
    assert "drivers.canopen.faulhaber_master" in graph["drivers.sim.canopen.sim_bus"]
    assert find_cycle({"a": frozenset({"b"}), "b": frozenset({"c"}), "c": frozenset({"a"})}) == ["a", "b", "c", "a"]
    annotation_only = ast.parse("if TYPE_CHECKING:\n    from engine.engine import Engine\n")
    assert [node.module for node in _import_nodes(annotation_only) if isinstance(node, ast.ImportFrom)] == [
        "engine.engine"
    ]


def test_no_import_cycle_between_modules() -> None:
    cycle = find_cycle(module_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


@pytest.mark.parametrize("granularity", ["package", "top-level package"])
def test_no_import_cycle_between_packages(granularity: str) -> None:
    known = modules()
    if granularity == "package":
        package_of = {name: module.package for name, module in known.items()}
    else:
        package_of = {name: name.partition(".")[0] for name in known}
    cycle = find_cycle(package_graph(package_of))
    assert cycle is None, f"{granularity} import cycle: " + " -> ".join(cycle or [])


@pytest.mark.parametrize(
    ("importer", "forbidden"),
    [
        ("engine", ("drivers", "server", "endoscan")),
        ("server", ("endoscan",)),
        ("drivers", ("server", "endoscan")),
    ],
)
def test_layering(importer: str, forbidden: tuple[str, ...]) -> None:
    assert imports_from(importer, forbidden) == []
