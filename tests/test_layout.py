"""The layering of docs/architecture.md, read from the source: each package imports only
the packages below it in ``PACKAGE_ORDER``, and inside the science rooms each module
imports only the modules before it in ``MODULE_ORDER`` (so no import cycle anywhere).
No function outside tests/ is longer than ``MAX_FUNCTION_LINES`` unless ``LONG_FUNCTIONS``
says why."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Lowest first: the science (plants, their optimal control, the closed loop), the learners,
# the store, the figures, the units of work, the dashboards, the orchestration.
PACKAGE_ORDER = [
    "plants",
    "optimal_control",
    "closed_loop",
    "learning",
    "storage",
    "figures",
    "tasks",
    "dashboards",
    "flows",
]
OUTSIDE = {"benchmarks", "scripts", "tests"}
#: Folders of Python run as files, beside the packages.
SCRIPT_FOLDERS = ["benchmarks", "scripts", "examples"]
MODULE_ORDER = {
    "plants": ["labels", "model", "models", "discretization", "sampling"],
    "optimal_control": ["compiled", "campaign", "relabel", "ocp"],
    "closed_loop": [
        "windows",
        "feedback",
        "metrics",
        "estimation",
        "features",
        "controllers",
        "simulation",
        "baselines",
        "bounded_restart",
        "certification",
    ],
    "learning": [
        "learners",
        "sealed_directory",
        "safe_estimator",
        "controller_schema",
        "onnx_export",
        "export",
        "native",
        "native_timing",
    ],
}


def imported_modules(source: str, module: str) -> set[str]:
    """Dotted names of every import in ``module`` at any depth (imports inside functions
    included); a relative import is resolved against ``module``'s package."""
    names = set()
    package = module.split(".")[:-1]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            target = ".".join([*base, *([node.module] if node.module else [])])
            if node.module is None:
                names.update(f"{target}.{alias.name}" for alias in node.names)
            else:
                names.add(target)
    return names


def modules_of(package: str) -> dict[str, str]:
    """Dotted module name -> source, for every module of ``package``."""
    paths = sorted((ROOT / package).rglob("*.py"))
    assert paths, f"{package}/ has no modules"
    return {".".join(path.relative_to(ROOT).with_suffix("").parts): path.read_text() for path in paths}


def test_imported_modules_sees_nested_and_relative_imports():
    source = "import numpy\ndef f():\n    from storage.store import TrajectoryStore\nfrom . import model\n"
    assert imported_modules(source, "plants.sampling") == {"numpy", "storage.store", "plants.model"}


def test_every_package_has_its_place():
    folders = {p.name for p in ROOT.iterdir() if (p / "__init__.py").exists()}
    assert folders - OUTSIDE == set(PACKAGE_ORDER)


@pytest.mark.parametrize("package", PACKAGE_ORDER)
def test_package_imports_only_the_packages_below_it(package):
    allowed = set(PACKAGE_ORDER[: PACKAGE_ORDER.index(package) + 1])
    project = set(PACKAGE_ORDER) | OUTSIDE
    offending = {}
    for module, source in modules_of(package).items():
        forbidden = {name.split(".")[0] for name in imported_modules(source, module)} & project - allowed
        if forbidden:
            offending[module] = sorted(forbidden)
    assert not offending, f"{package}/ may import only {sorted(allowed)} of the project: {offending}"


@pytest.mark.parametrize("package", sorted(MODULE_ORDER))
def test_modules_import_only_the_modules_before_them(package):
    order = MODULE_ORDER[package]
    modules = modules_of(package)
    rooms = {module.split(".")[1] for module in modules if module.count(".") >= 1} - {"__init__"}
    assert rooms == set(order), f"MODULE_ORDER[{package!r}] must list exactly {sorted(rooms)}"
    offending = {}
    for module, source in modules.items():
        if module.endswith("__init__"):
            continue
        room = module.split(".")[1]
        for name in imported_modules(source, module):
            parts = name.split(".")
            if parts[0] != package or len(parts) < 2 or parts[1] == room:
                continue
            if order.index(parts[1]) > order.index(room):
                offending.setdefault(module, []).append(name)
    assert not offending, f"{package}/: modules import later ones (order {order}): {offending}"


def test_no_import_name_of_python_control():
    """python-control installs ``control``; a control engineer's environment has it."""
    assert not (ROOT / "control").exists()


#: Lines of a function's body, its docstring included; the signature does not count (a
#: typer command's options are its signature), nor do the functions nested in it, which
#: are measured on their own.
MAX_FUNCTION_LINES = 60
#: "path::qualified name" -> why it may be longer.
LONG_FUNCTIONS: dict[str, str] = {}


def function_lengths(source: str) -> dict[str, int]:
    """Qualified name (``Class.method``, ``outer.inner``) -> body lines of every function
    of ``source``, each without the functions nested in it."""
    lengths: dict[str, int] = {}

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                name = prefix + child.name
                lines = set(range(child.body[0].lineno, child.end_lineno + 1))
                for inner in ast.walk(child):
                    if inner is not child and isinstance(inner, ast.FunctionDef | ast.AsyncFunctionDef):
                        lines -= set(range(inner.lineno, inner.end_lineno + 1))
                lengths[name] = max(lengths.get(name, 0), len(lines))
                visit(child, name + ".")
            elif isinstance(child, ast.ClassDef):
                visit(child, prefix + child.name + ".")
            else:
                visit(child, prefix)

    visit(ast.parse(source), "")
    return lengths


def project_function_lengths() -> dict[str, int]:
    """``path::qualified name`` -> body lines, for every function outside tests/."""
    paths = [path for folder in PACKAGE_ORDER + SCRIPT_FOLDERS for path in sorted((ROOT / folder).rglob("*.py"))]
    return {
        f"{path.relative_to(ROOT).as_posix()}::{name}": length
        for path in paths
        for name, length in function_lengths(path.read_text()).items()
    }


def test_function_lengths_count_the_body_without_nested_functions():
    source = (
        "class A:\n"
        "    def method(\n"
        "        self,\n"
        "        option=1,\n"
        "    ):\n"
        '        """Doc."""\n'
        "        def inner():\n"
        "            return 1\n"
        "\n"
        "        return inner()\n"
    )
    assert function_lengths(source) == {"A.method": 3, "A.method.inner": 1}


def test_no_function_is_longer_than_the_limit_without_a_reason():
    too_long = {
        name: length
        for name, length in project_function_lengths().items()
        if length > MAX_FUNCTION_LINES and name not in LONG_FUNCTIONS
    }
    assert not too_long, (
        f"functions over {MAX_FUNCTION_LINES} lines (split them into named steps, or add each to "
        f"LONG_FUNCTIONS with its reason): {too_long}"
    )


def test_every_long_function_allowed_is_still_long():
    """The allow-list shrinks as functions are split: an entry names a function that is
    still over the limit, and says why."""
    lengths = project_function_lengths()
    stale = [name for name in LONG_FUNCTIONS if lengths.get(name, 0) <= MAX_FUNCTION_LINES]
    assert not stale, f"LONG_FUNCTIONS entries that are no longer over {MAX_FUNCTION_LINES} lines (or gone): {stale}"
    assert all(isinstance(reason, str) and reason.strip() for reason in LONG_FUNCTIONS.values())
