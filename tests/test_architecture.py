"""Imports run one way: schemas <- tasks, archive, synthetic <- flows.

A module counts as imported whether by an import statement or by a literal name given
to ``importlib.import_module`` or ``__import__``. A package with a public entry is
entered there only: outside it, nothing names its modules or what its ``__init__`` does
not export.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.conftest import REPO

FORBIDDEN = {
    "schemas": {"tasks", "archive", "flows", "synthetic"},
    "tasks": {"archive", "flows", "synthetic"},
    "archive": {"tasks", "flows", "synthetic"},
    "synthetic": {"tasks", "archive", "flows"},
}
# Packages entered only through their ``__init__``, and the files that test their
# insides (and so may reach past it).
PUBLIC_ENTRIES = {
    "tasks.gapfill": ("tests/test_gapfill*.py",),
}
# The folders whose modules are held to the rules.
CHECKED = ("flows", "tasks", "schemas", "archive", "synthetic", "bench", "tests")


@dataclass
class Imports:
    """What one module imports: ``modules`` by dotted name (``from a import b`` gives
    ``a`` and ``a.b``, as ``b`` may be a module), ``attributes`` the dotted names read
    off an imported module (``gapfill.fill_gaps`` after ``from tasks import gapfill``),
    and the lines of imports by a computed name."""

    modules: set[str] = field(default_factory=set)
    attributes: set[str] = field(default_factory=set)
    computed: list[int] = field(default_factory=list)


def scan(source: str) -> Imports:
    """The imports of one module's ``source``."""
    tree = ast.parse(source)
    found = Imports()
    aliases: dict[str, str] = {}  # local name -> the module it is bound to
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                found.modules.add(alias.name)
                if alias.asname:
                    aliases[alias.asname] = alias.name
                else:
                    aliases[alias.name.split(".")[0]] = alias.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.modules.add(node.module)
            for alias in node.names:
                found.modules.add(f"{node.module}.{alias.name}")
                aliases[alias.asname or alias.name] = f"{node.module}.{alias.name}"
        elif isinstance(node, ast.Call) and _is_dynamic_import(node.func):
            target = node.args[0] if node.args else None
            if isinstance(target, ast.Constant) and isinstance(target.value, str):
                found.modules.add(target.value)
            else:
                found.computed.append(node.lineno)
    # Whole chains only: ``gapfill.auto.fill_auto_trial``, not also ``gapfill.auto``.
    inner = {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and id(node) not in inner:
            dotted = _dotted(node)
            if dotted is not None:
                head, _, rest = dotted.partition(".")
                if head in aliases and rest:
                    found.attributes.add(f"{aliases[head]}.{rest}")
    return found


def _is_dynamic_import(func: ast.expr) -> bool:
    if isinstance(func, ast.Attribute):
        return func.attr == "import_module"
    return isinstance(func, ast.Name) and func.id in ("import_module", "__import__")


def _dotted(node: ast.expr) -> str | None:
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return None
    return ".".join([node.id, *reversed(parts)])


def imported_packages(path: Path) -> set[str]:
    """Top-level packages a module imports."""
    return {name.split(".")[0] for name in scan(path.read_text()).modules}


def public_names(package: str) -> set[str]:
    """The names a package's ``__init__`` lists in ``__all__``."""
    init = REPO / package.replace(".", "/") / "__init__.py"
    for node in ast.parse(init.read_text()).body:
        if isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets
        ):
            return set(ast.literal_eval(node.value))
    raise AssertionError(f"{init.relative_to(REPO)} declares no __all__")


def reaches_inside(imports: Imports, package: str, public: set[str]) -> list[str]:
    """The names by which a module reaches past ``package``'s public entry."""
    inside = []
    for name in sorted(imports.modules | imports.attributes):
        if name.startswith(package + "."):
            first = name[len(package) + 1 :].split(".")[0]
            if first not in public:
                inside.append(name)
    return inside


def checked_files() -> list[Path]:
    files = [f for folder in CHECKED for f in (REPO / folder).rglob("*.py")]
    assert files, "no modules found"
    return files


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


@pytest.mark.parametrize("package", sorted(PUBLIC_ENTRIES))
def test_packages_are_entered_through_their_public_entry(package):
    public = public_names(package)
    folder = REPO / package.replace(".", "/")
    exempt = {f for pattern in PUBLIC_ENTRIES[package] for f in REPO.glob(pattern)}
    assert exempt, f"no tests of {package}'s insides match {PUBLIC_ENTRIES[package]}"
    breaches = []
    for f in checked_files():
        if f in exempt or folder in f.parents:
            continue
        inside = reaches_inside(scan(f.read_text()), package, public)
        breaches += [f"{f.relative_to(REPO)}: {name}" for name in inside]
    assert not breaches, f"past {package}'s public entry:\n" + "\n".join(breaches)


def test_public_entry_exports_what_it_names():
    for package in PUBLIC_ENTRIES:
        init = REPO / package.replace(".", "/") / "__init__.py"
        bound = set()
        for node in ast.parse(init.read_text()).body:
            if isinstance(node, ast.ImportFrom):
                bound.update(alias.asname or alias.name for alias in node.names)
        assert public_names(package) <= bound, f"{package}.__all__ names what it does not import"


def test_store_imports_nothing_by_a_computed_name():
    """A name computed at run time (a class path read from a file, say) could be any
    stage's module: the store must not import that way, as no static check can tell
    what it reaches."""
    files = sorted((REPO / "archive").rglob("*.py"))
    assert files, "archive/ has no modules"
    found = {str(f.relative_to(REPO)): scan(f.read_text()).computed for f in files}
    assert not {f: lines for f, lines in found.items() if lines}, "imports by a computed name"


def test_the_scan_sees_every_way_of_importing():
    source = (
        "import importlib\n"
        "from importlib import import_module\n"
        "import tasks.gapfill.rigid as rigid\n"
        "from tasks import gapfill\n"
        "from tasks.gapfill import fill_gaps, neighbours\n"
        "importlib.import_module('flows.stages')\n"
        "import_module('tasks.ik')\n"
        "__import__('tasks.gapfill.pca')\n"
        "importlib.import_module(name)\n"
        "gapfill.auto.fill_auto_trial\n"
        "gapfill.fill_gaps\n"
    )
    found = scan(source)
    assert {"flows.stages", "tasks.ik", "tasks.gapfill.pca", "tasks.gapfill.rigid"} <= found.modules
    assert found.computed == [9]
    assert "tasks.gapfill.auto.fill_auto_trial" in found.attributes
    public = {"fill_gaps"}
    assert reaches_inside(found, "tasks.gapfill", public) == [
        "tasks.gapfill.auto.fill_auto_trial",
        "tasks.gapfill.neighbours",
        "tasks.gapfill.pca",
        "tasks.gapfill.rigid",
    ]
    assert {"flows", "tasks"} <= {name.split(".")[0] for name in found.modules}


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
