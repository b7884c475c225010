"""The central ``slow`` rule of tests/conftest.py names tests, modules and fixtures that exist:
a renamed test must not silently fall back into the quick subset."""

from __future__ import annotations

import re

from tests.conftest import HEAVY_TESTS, SLOW_FIXTURES, SLOW_MODULES, SLOW_TESTS, TESTS


def test_every_named_module_and_test_exists():
    missing = [module for module in SLOW_MODULES if not (TESTS / module).is_file()]
    for module, name in SLOW_TESTS | HEAVY_TESTS:
        path = TESTS / module
        if not path.is_file() or not re.search(rf"^(async )?def {name}\(", path.read_text(), re.MULTILINE):
            missing.append(f"{module}::{name}")
    assert missing == []


def test_every_named_fixture_is_defined():
    sources = "\n".join(path.read_text() for path in TESTS.rglob("*.py"))
    undefined = [name for name in SLOW_FIXTURES if not re.search(rf"^def {name}\(", sources, re.MULTILINE)]
    assert undefined == []
