"""The CLI answers at once: ``--help``, ``models``, ``info`` and ``check`` import neither
Prefect nor Dask nor the learners (their imports took most of a minute on a loaded
machine); each command imports what it runs."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

#: Packages that only the long-running commands need.
HEAVY = ("prefect", "distributed", "dask", "sklearn", "skops", "bokeh", "matplotlib")


def _loaded_after(code: str, heavy: tuple[str, ...] = HEAVY) -> list[str]:
    """The ``heavy`` packages in sys.modules after ``code`` ran in a fresh interpreter."""
    probe = f"{code}\nimport json, sys\nprint(json.dumps(sorted(m for m in {heavy!r} if m in sys.modules)))"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def _invoking(*args: str) -> str:
    return (
        "from typer.testing import CliRunner\nfrom flows.cli import app\n"
        f"result = CliRunner().invoke(app, {list(args)!r})\n"
        "assert result.exit_code == 0, result.output\n"
    )


def test_importing_the_cli_loads_no_heavy_package():
    assert _loaded_after("import flows.cli") == []


@pytest.mark.parametrize("args", [("--help",), ("models",), ("generate", "--help"), ("serve", "--help")])
def test_quick_commands_load_no_heavy_package(args):
    assert _loaded_after(_invoking(*args)) == []


def test_info_and_check_of_a_store_load_no_heavy_package(tmp_path):
    from optimal_control.campaign import CampaignSpec
    from storage.store import TrajectoryStore

    url = str(tmp_path / "empty.zarr")
    TrajectoryStore.open_or_create(url, CampaignSpec(model="parallel_reactor", n_scenarios=4, seed=0), 2)
    # info reads the store's attributes and index with zarr alone; check reads the data
    # lazily, with xarray (and dask's lazy arrays, not distributed).
    assert _loaded_after(_invoking("info", url), (*HEAVY, "xarray")) == []
    store_heavy = tuple(name for name in HEAVY if name != "dask")
    assert _loaded_after(_invoking("check", url, "--sample", "0"), store_heavy) == []
