"""Plant failures named once (issue 28): a plant whose OCP cannot be built on the workers
stops `generate` at its first chunk with the plant's own message on one line (before: all
chunks retried, 242 lines of stderr, the cause unnamed, and `info` said "pending 20,
failed 0"); the chunk that hit it counts as failed and a rerun with the plant fixed
resumes it; a user's module that raises at import exits 2 naming the module and the
exception (before: exit 1, unnamed; a JSONDecodeError worded as a refusal)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest
from typer.testing import CliRunner

from flows.prefect_server import PROGRAMS as BIN
from plants.model import MODEL_PATHS_ENV, TRUSTED_MODELS_ENV
from storage.store import TrajectoryStore

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "my_plant.py"

#: The example's two tanks, whose dynamics raise CasADi's own (two-line) error whenever
#: they are called inside a Dask worker after the import's check: the plant imports and
#: passes every check in the CLI and on the worker, and fails only where the OCP is built.
BROKEN_ON_WORKERS = """
import dataclasses

import casadi as ca

from user_tanks import TWO_TANKS

_calls = []


def _in_a_dask_worker():
    from distributed import get_worker

    try:
        get_worker()
    except ValueError:
        return False
    return True


def _dynamics(x, u, w):
    _calls.append(1)
    if BROKEN and len(_calls) > 1 and _in_a_dask_worker():
        ca.mtimes(ca.SX.sym("a", 2, 2), ca.SX.sym("b", 3, 3))
    return TWO_TANKS.dynamics(x, u, w)


BROKEN = True
PLANT = dataclasses.replace(TWO_TANKS, name="tanks_broken_on_workers", dynamics=_dynamics)
"""


@pytest.fixture
def user_modules(tmp_path, monkeypatch):
    directory = tmp_path / "user"
    directory.mkdir()
    shutil.copy(EXAMPLE, directory / "user_tanks.py")
    monkeypatch.syspath_prepend(str(directory))
    for name in (TRUSTED_MODELS_ENV, MODEL_PATHS_ENV):
        monkeypatch.setenv(name, "")
    return directory


def _generate(store: Path, model: str, env: dict) -> subprocess.CompletedProcess:
    command = [str(BIN / "mpc-factory"), "generate", "--store", str(store), "--model", model]
    command += ["--n-scenarios", "12", "--seed", "4", "--chunk-size", "3", "--workers", "1"]
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_an_ocp_that_cannot_be_built_on_the_workers_stops_the_run_at_its_first_chunk(
    prefect_server, tmp_path, user_modules
):
    from flows.cli import app

    (user_modules / "broken_tanks.py").write_text(BROKEN_ON_WORKERS)
    env = {**os.environ, "PREFECT_API_URL": prefect_server, "COLUMNS": "300"}
    env["PYTHONPATH"] = os.pathsep.join([str(user_modules), env.get("PYTHONPATH", str(ROOT))])
    store = tmp_path / "broken.zarr"
    done = _generate(store, "broken_tanks:PLANT", env)
    output = done.stdout + done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert done.returncode == 2, output[-3000:]
    assert "its OCP cannot be built" in last and "Matrix product with incompatible dimensions" in last, last
    assert 'Assertion "x.size2()==y.size1()" failed: Matrix product' in last, "CasADi's two lines, joined"
    assert "retrying" not in output and "Re-run" not in output and "resumes" not in last, output[-3000:]
    counts = TrajectoryStore(str(store)).counts()
    # The chunk that hit it is failed (and one a worker had started before the run stopped).
    assert counts["failed"] in (3, 6) and counts["failed"] + counts["pending"] == 12, counts
    info = CliRunner().invoke(app, ["info", str(store)])
    assert info.exit_code == 0 and f"'failed': {counts['failed']}" in info.output, info.output

    # The plant fixed, the same command resumes: the failed chunk is solved again.
    (user_modules / "broken_tanks.py").write_text(BROKEN_ON_WORKERS.replace("BROKEN = True", "BROKEN = False"))
    again = _generate(store, "broken_tanks:PLANT", env)
    assert again.returncode == 0, (again.stdout + again.stderr)[-3000:]
    counts = TrajectoryStore(str(store)).counts()
    assert counts["pending"] == 0 and counts["failed"] == 0, counts


IMPORT_FAILURES = {
    # the module's source -> what its one line must say
    'raise RuntimeError("first line\\nsecond line")': "raised RuntimeError: first line second line",
    'import json\njson.loads("{not json")': "raised JSONDecodeError: Expecting property name",
    "1 / 0": "raised ZeroDivisionError: division by zero",
}


def test_a_users_module_that_raises_at_import_exits_2_naming_the_module_and_the_exception(tmp_path, user_modules):
    from flows.cli import app

    runner = CliRunner()
    for i, (source, message) in enumerate(IMPORT_FAILURES.items()):
        module = f"raising_plant_{i}"
        (user_modules / f"{module}.py").write_text(source + "\n")
        store = tmp_path / f"{module}.zarr"
        args = ["generate", "--model", f"{module}:PLANT", "--store", str(store), "--n-scenarios", "2", "--seed", "0"]
        result = runner.invoke(app, args)
        assert result.exit_code == 2, (source, result.output)
        lines = result.output.strip().splitlines()
        assert len(lines) == 1, (source, result.output)
        assert f"importing module '{module}'" in lines[0] and message in lines[0], (source, lines[0])
        assert "refused" not in lines[0], (source, lines[0])  # the module's error, not a plant's check
        assert not store.exists(), source


def test_a_chunk_failed_before_any_attempt_counts_as_failed_and_is_resumed(tmp_path):
    """The store's record of a chunk whose OCP could not be built: failed (info), and still
    work to resume (pending_chunks); a chunk whose solves failed is not resumed."""
    import numpy as np

    from optimal_control.campaign import CampaignSpec
    from tasks.solving import solve_chunk

    store = TrajectoryStore.create(
        str(tmp_path / "c.zarr"), CampaignSpec(model="van_der_pol", n_scenarios=6, seed=1, horizon=10), chunk_size=2
    )
    store.mark_not_attempted(1)
    assert store.counts()["failed"] == 2 and store.counts()["pending"] == 4
    assert store.pending_chunks() == [0, 1, 2]
    solve_chunk(store.url, 1)
    assert store.pending_chunks() == [0, 2] and np.all(store.status()[2:4] != 0)


def test_a_build_failure_is_one_line_naming_the_plant_and_stops_the_run():
    from tasks.prefect_tasks import _plant_failure, hopeless
    from tasks.solving import PlantBuildFailed

    error = PlantBuildFailed("model 'm': its OCP cannot be built on vm (RuntimeError: a\nb)")
    assert hopeless(error) == "model 'm': its OCP cannot be built on vm (RuntimeError: a b)"
    assert _plant_failure(error) and not _plant_failure(OSError(28, "No space left on device"))
