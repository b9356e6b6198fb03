"""The library's import graph, read from the source with ``ast``: no cycles, and no import of the sample scenes.

Every import counts, those inside functions too (a lazy import still ties two modules together). Importing a
submodule also runs its packages' ``__init__``; those implicit edges are left out, as Python resolves them first.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"warp_ao": ROOT / "warp_ao", "warp_ao.kernels": ROOT / "kernels"}
"""Dotted package name -> its folder (``kernels/`` ships as ``warp_ao.kernels``, see pyproject.toml)."""


def library_modules() -> dict[str, Path]:
    """Every module of the library: dotted name -> file."""
    modules = {}
    for package, folder in PACKAGES.items():
        for path in sorted(folder.rglob("*.py")):
            parts = list(path.relative_to(folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join([package, *parts])] = path
    return modules


def imported_names(path: Path, module: str) -> set[str]:
    """Dotted names a module imports, ``from a.b import c`` as both ``a.b`` and ``a.b.c``, relative ones resolved."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)
    return names


def import_graph() -> dict[str, set[str]]:
    """Library module -> the library modules it imports."""
    modules = library_modules()
    return {
        name: {n for n in imported_names(path, name) if n in modules and n != name} for name, path in modules.items()
    }


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle (its modules in order, the first repeated at the end), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: finished
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for target in sorted(graph[node]):
            if state.get(target) == 1:
                return path[path.index(target) :] + [target]
            if target not in state:
                found = visit(target)
                if found:
                    return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_graph_reads_the_known_imports():
    """The walk sees lazy imports inside functions and resolves packages: a few edges the library is known to have."""
    graph = import_graph()
    assert "warp_ao.usd.reader" in graph["warp_ao.bake"], "bake imports the reader inside bake()"
    assert "warp_ao.kernels.microbuffer" in graph["warp_ao.occlusion"]
    assert "warp_ao.frames" in graph["warp_ao.distribute"]


@pytest.mark.parametrize(
    ("graph", "expected"),
    [
        ({"a": {"b"}, "b": {"c"}, "c": set()}, None),
        ({"a": {"b"}, "b": {"a"}}, ["a", "b", "a"]),
        ({"a": {"b"}, "b": {"c"}, "c": {"b"}}, ["b", "c", "b"]),
        ({"a": {"a2"}, "a2": set(), "b": {"a"}}, None),
    ],
)
def test_find_cycle(graph, expected):
    assert find_cycle(graph) == expected


def test_library_has_no_import_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_library_does_not_import_the_sample_scenes():
    """The sample scenes (``scenes/``, shipped as ``warp_ao.scenes``) are for tests, tools and ``warp-ao demo``;
    the library does not depend on them. The command line's ``demo`` writes one, so ``warp_ao.cli`` may."""
    modules = library_modules()

    def scenes(name: str) -> bool:
        parts = name.split(".")
        return parts[0] == "scenes" or parts[:2] == ["warp_ao", "scenes"]

    offenders = {
        name: sorted(n for n in imported_names(path, name) if scenes(n))
        for name, path in modules.items()
        if not name.startswith("warp_ao.scenes") and name != "warp_ao.cli"
    }
    offenders = {name: found for name, found in offenders.items() if found}
    assert not offenders, f"library modules import the sample scenes: {offenders}"
