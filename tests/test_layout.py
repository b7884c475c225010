"""The layering of docs/architecture.md, read from the source: each package imports only
the packages below it in ``PACKAGE_ORDER``, and inside the science rooms each module
imports only the modules before it in ``MODULE_ORDER`` (so no import cycle anywhere)."""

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
    ],
    "learning": ["learners", "export"],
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
