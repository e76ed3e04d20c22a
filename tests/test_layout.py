"""The package's shape: one installed name, floors that no import climbs, no circle of imports."""

from __future__ import annotations

import ast
import functools
import importlib
import importlib.metadata
from pathlib import Path

import pytest

import ctm
from ctm.apps.forkserver import PRELOAD

PACKAGE = Path(ctm.__file__).parent
# The floors, lowest first: each may import those below it, never those above.
FLOORS = {"ctm.common": 0, "ctm.drive": 1, "ctm.runtime": 2, "ctm.services": 3, "ctm.apps": 4, "ctm.cli": 5,
          "ctm.entry": 6, "ctm.__main__": 7}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def floor_of(module: str) -> int | None:
    found = [floor for prefix, floor in FLOORS.items() if module == prefix or module.startswith(prefix + ".")]
    return found[0] if found else None


def run_as_main(node: ast.AST) -> bool:
    """`if __name__ == "__main__":`: what runs when the module is executed, not what importing it needs."""
    return (isinstance(node, ast.If) and isinstance(node.test, ast.Compare) and isinstance(node.test.left, ast.Name)
            and node.test.left.id == "__name__")


@functools.cache
def imports() -> dict[str, set[str]]:
    """Every ctm module → the ctm modules it imports, at its top or inside a function (not in its
    `__main__` block)."""
    graph: dict[str, set[str]] = {}
    for path in PACKAGE.rglob("*.py"):
        name, found = module_name(path), set()
        tree = ast.parse(path.read_text())
        tree.body = [node for node in tree.body if not run_as_main(node)]
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found |= {alias.name for alias in node.names if alias.name.startswith("ctm")}
            elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("ctm") and not node.level:
                found |= {f"{node.module}.{alias.name}" if f"{node.module}.{alias.name}" in all_modules()
                          else node.module for alias in node.names}
        graph[name] = found - {name}
    return graph


@functools.cache  # read once: the graph asks it of every name imported
def all_modules() -> frozenset[str]:
    return frozenset(module_name(path) for path in PACKAGE.rglob("*.py"))


def test_ctm_is_the_only_name_the_distribution_installs() -> None:
    top_level = importlib.metadata.distribution("ctm").read_text("top_level.txt")
    assert top_level is not None and top_level.split() == ["ctm"]
    for generic in ("common", "services", "scenarios"):
        with pytest.raises(ModuleNotFoundError):
            importlib.import_module(generic)


def test_no_import_climbs_a_floor() -> None:
    climbing = [f"{module} imports {target}" for module, targets in imports().items() for target in targets
                if (low := floor_of(module)) is not None and (high := floor_of(target)) is not None and high > low]
    assert climbing == []


def test_no_circle_of_imports() -> None:
    graph = {module: {t for t in targets if t in all_modules()} for module, targets in imports().items()}
    state: dict[str, str] = {}
    circles: list[list[str]] = []

    def visit(module: str, path: list[str]) -> None:
        state[module] = "open"
        for target in sorted(graph.get(module, ())):
            if state.get(target) == "open":
                circles.append(path[path.index(target):] + [target])
            elif target not in state:
                visit(target, [*path, target])
        state[module] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    assert circles == []


def test_every_module_the_forkserver_preloads_exists() -> None:
    """multiprocessing's forkserver takes module names: importing them here would cost the launcher
    what the forkserver saves, so the names are checked instead."""
    for name in PRELOAD:
        assert importlib.util.find_spec(name) is not None, name
