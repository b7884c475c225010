"""The layering of docs/architecture.md, read from the source: the science in control/
imports nothing of the other packages, and learning/ only control/ of them."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT_PACKAGES = {"control", "learning", "storage", "tasks", "flows", "dashboards", "figures",
                    "benchmarks", "scripts", "tests"}
ALLOWED = {"control": {"control"}, "learning": {"control", "learning"}}


def imported_packages(source: str, package: str) -> set[str]:
    """Top-level names of every import in a module of ``package``, at any depth
    (imports inside functions included), relative imports counted as ``package``."""
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            names.add(package if node.level else node.module.split(".")[0])
    return names


def test_imported_packages_sees_nested_and_relative_imports():
    source = "import numpy\ndef f():\n    from storage.store import TrajectoryStore\nfrom . import model\n"
    assert imported_packages(source, "control") == {"numpy", "storage", "control"}


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_package_imports_only_what_the_layering_allows(package):
    modules = sorted((ROOT / package).rglob("*.py"))
    assert modules, f"{package}/ has no modules"
    offending = {}
    for path in modules:
        forbidden = (imported_packages(path.read_text(), package) & PROJECT_PACKAGES) - ALLOWED[package]
        if forbidden:
            offending[str(path.relative_to(ROOT))] = sorted(forbidden)
    assert not offending, f"{package}/ may import only {sorted(ALLOWED[package])} of the project: {offending}"
