"""Imports run one way: schemas <- tasks, archive, synthetic <- flows."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.conftest import REPO

FORBIDDEN = {
    "schemas": {"tasks", "archive", "flows", "synthetic"},
    "tasks": {"archive", "flows", "synthetic"},
    "archive": {"tasks", "flows", "synthetic"},
    "synthetic": {"tasks", "archive", "flows"},
}


def imported_packages(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_only_downward(package):
    files = list((REPO / package).rglob("*.py"))
    if package != "synthetic":
        assert files, f"{package}/ has no modules"
    for f in files:
        bad = imported_packages(f) & FORBIDDEN[package]
        assert not bad, f"{f.relative_to(REPO)} imports {sorted(bad)}"


def test_tasks_and_schemas_do_not_need_prefect():
    for package in ("schemas", "tasks"):
        for f in (REPO / package).rglob("*.py"):
            assert "prefect" not in imported_packages(f), f"{f.relative_to(REPO)} imports prefect"


def _flows_imports(path: Path) -> set[str]:
    """The flows modules ``path`` imports, at module level or inside functions."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "flows":
                found.update(f"flows.{a.name}" for a in node.names)
            elif node.module.startswith("flows."):
                found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("flows."))
    return found


def test_the_flows_modules_import_one_another_without_a_cycle():
    graph = {f"flows.{p.stem}": _flows_imports(p) for p in (REPO / "flows").glob("*.py")}
    done: set[str] = set()

    def visit(module: str, path: tuple[str, ...]) -> None:
        assert module not in path, "import cycle: " + " -> ".join((*path[path.index(module):], module))
        if module in done:
            return
        for imported in graph.get(module, ()):
            visit(imported, (*path, module))
        done.add(module)

    for module in sorted(graph):
        visit(module, ())
