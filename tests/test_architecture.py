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
