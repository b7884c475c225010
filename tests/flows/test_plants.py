"""Any plant through the whole pipeline: the two-input CSTR by name, and a user's plant
in one file (examples/my_plant.py, copied to a temporary directory) by module:attr;
every way a plant can be wrong is refused before any solve, nothing written."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from typer.testing import CliRunner
from xarray.testing import assert_identical

from closed_loop.simulation import simulate_closed_loop
from flows.config import GenerateConfig
from flows.generate import generate
from flows.prefect_server import PROGRAMS as BIN
from learning.export import OutputFeedback, load_controller
from plants.model import MODEL_PATHS_ENV, TRUSTED_MODELS_ENV, get_model
from storage import schema
from storage.store import TrajectoryStore
from tests.flows.conftest import comparable

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "my_plant.py"


def _cli_env(prefect_server: str, *paths) -> dict:
    python_path = os.pathsep.join([*map(str, paths), os.environ.get("PYTHONPATH", str(ROOT))])
    return {**os.environ, "PREFECT_API_URL": prefect_server, "PYTHONPATH": python_path, "COLUMNS": "300"}


def test_a_killed_cstr_campaign_resumes_to_the_clean_one(prefect_server, tmp_path):
    clean = tmp_path / "clean.zarr"
    fields = dict(model="cstr", n_scenarios=30, seed=3)
    generate(GenerateConfig(**fields, store=str(clean), chunk_size=5, workers=2))
    killed = tmp_path / "killed.zarr"
    command = [str(BIN / "mpc-factory"), "generate", "--store", str(killed), "--model", "cstr"]
    command += ["--n-scenarios", "30", "--seed", "3", "--chunk-size", "1", "--workers", "1"]
    with open(tmp_path / "cli.log", "w") as log:
        process = subprocess.Popen(
            command, env=_cli_env(prefect_server), stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
    try:
        deadline, solved = time.monotonic() + 180, 0
        while time.monotonic() < deadline and process.poll() is None and solved < 3:
            try:
                solved = int(np.sum(TrajectoryStore(str(killed)).status() != schema.PENDING))
            except (ValueError, FileNotFoundError, KeyError):
                solved = 0  # not there yet, or the template is being written
            time.sleep(0.02)
    finally:
        os.killpg(process.pid, signal.SIGKILL)  # the CLI and its LocalCluster's processes
        process.wait()
    assert solved >= 3, (tmp_path / "cli.log").read_text()[-3000:]
    pending = TrajectoryStore(str(killed)).pending_chunks()
    assert 0 < len(pending) < 30, "the run finished before it could be interrupted"
    summary = generate(GenerateConfig(**fields, store=str(killed), chunk_size=1, workers=2))
    assert summary["chunks_solved"] == pending
    assert_identical(comparable(killed), comparable(clean))
    assert comparable(clean).sizes["input"] == 2


def test_reproduce_the_cstr_by_name_end_to_end(prefect_server, tmp_path):
    """`reproduce --model cstr` at a small size: the plant's own M and m, a regressor of
    both inputs, and its exported controller stepped by the runtime.  (Its --baselines
    stage compiles an NMPC NLP per remaining horizon, 7 minutes on a cold cache: the
    baselines stage of any plant is tested on van der Pol, tests/flows/test_reproduce.py.)"""
    out = tmp_path / "cstr"
    command = [str(BIN / "mpc-factory"), "reproduce", "--model", "cstr", "--out", str(out)]
    command += ["--n-q", "8", "--n-v", "6", "--workers", "2"]
    result = subprocess.run(command, env=_cli_env(prefect_server), capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    report = (out / "report.md").read_text()
    plant = get_model("cstr")
    assert report.startswith("# Alamir's heuristic on cstr") and "RandomForestRegressor" in report
    for m in plant.study_sizes.m_values:
        assert f"\n| {m} | " in report
    assert "confusion_matrices" not in report  # a regressor has none
    assert "## The deployable output feedback" in report
    for name in ("parameter_dispersion", "solve_time_cdf", "optimal_inputs", "closed_loop"):
        assert (out / "figures" / f"{name}.png").read_bytes()[:4] == b"\x89PNG", name
    assert (out / "report.html").stat().st_size > 0
    m_last = max(plant.study_sizes.m_values)
    controller = load_controller(out / "controllers" / f"m{m_last}")
    assert controller.target_kind == "inputs" and controller.M == plant.study_sizes.M
    ideal = TrajectoryStore(str(out / "stores" / "ideal.zarr")).load()
    batch = simulate_closed_loop(
        plant, controller, ideal["x0"].values[:1], ideal["w"].values[:1], M=controller.M, horizon=plant.horizon
    )
    runtime = OutputFeedback(controller)
    applied = np.array([runtime.step(batch.y[0, k]) for k in range(plant.horizon)])
    np.testing.assert_array_equal(applied, batch.u[0])
    assert applied.shape == (plant.horizon, 2)


@pytest.fixture
def user_plant(tmp_path, monkeypatch):
    """examples/my_plant.py as a user's module in this test's directory, importable here
    only (its directory is on this process's sys.path, not on the workers' PYTHONPATH)."""
    directory = tmp_path / "user"
    directory.mkdir()
    shutil.copy(EXAMPLE, directory / "user_tanks.py")
    monkeypatch.syspath_prepend(str(directory))
    for name in (TRUSTED_MODELS_ENV, MODEL_PATHS_ENV):
        monkeypatch.setenv(name, "")  # restored after the test: the trust stays here
    return directory


def test_a_users_plant_in_one_file_runs_through_generate_reproduce_and_the_dashboard(
    prefect_server, tmp_path, user_plant
):
    from flows.cli import app
    from flows.reproduce import ReproduceConfig, reproduce

    name = "user_tanks:TWO_TANKS"
    store = tmp_path / "tanks.zarr"
    summary = generate(GenerateConfig(model=name, n_scenarios=6, seed=1, store=str(store), chunk_size=3, workers=2))
    assert summary["counts"]["solved"] + summary["counts"].get("solved_on_fallback", 0) == 6
    ds = xr.open_zarr(str(store))
    assert json.loads(ds.attrs["campaign_config"])["model"] == name and ds.attrs["model"] == "two_tanks"
    assert list(ds["input"].values) == ["q1", "q2"]

    out = tmp_path / "repro"
    result = reproduce(ReproduceConfig(model=name, out=str(out), n_q=10, n_v=6, workers=2))
    plant = get_model(name)
    assert [row["m"] for row in result["rows"]] == list(plant.study_sizes.m_values)
    report = (out / "report.md").read_text()
    assert report.startswith(f"# Alamir's heuristic on {name}") and "RandomForestRegressor" in report
    controller = load_controller(out / "controllers" / f"m{max(plant.study_sizes.m_values)}")
    assert controller.M == plant.study_sizes.M and controller.input_upper.tolist() == [1.0, 1.0]

    html = tmp_path / "views.html"
    export = ["dashboard", "--model", name, "--store-root", str(out), "--export", str(html)]
    export += ["--store", "stores/train.zarr", "--results", "results"]
    outcome = CliRunner().invoke(app, export)
    assert outcome.exit_code == 0, outcome.output
    assert html.stat().st_size > 0


BAD_PLANTS = {
    # field changed -> what the one-line refusal must say
    "dynamics=lambda x, u, w: ca.vertcat(x[0], x[1], u[0])": "dynamics() returns 3 values, expected 2",
    "output=lambda x, u, w: ca.vertcat(x[0], x[1])": "output() returns 2 values, expected 1",
    "stage_cost=lambda x, u, w: ca.vertcat(x[0], x[1])": "stage_cost() returns 2 values, expected 1",
    "input_upper=(1.0,)": "input_upper has 1 entries, expected 2",
    "x0_lower=(0.2, 0.2, 0.2)": "x0_lower has 3 entries, expected 2",
    "w_sigma=(0.2,)": "w_sigma has 1 entries, expected 2",
    "input_lower=(0.0, 2.0)": "input_lower must not exceed input_upper, got 2.0 > 1.0 at entry 1",
    "x0_lower=(3.0, 0.2)": "x0_lower must not exceed x0_upper, got 3.0 > 2.0 at entry 0",
    "input_upper=(1.0, float('inf'))": "input_upper must be finite",
    "dynamics=lambda x, u, w: ca.vertcat(ca.log(x[0] - 5.0), x[1])": "dynamics is not finite at the centre of X0",
    "output=lambda x, u, w: 1.0 / (x[1] - 1.1)": "output is not finite at the centre of X0",
    "stage_cost=lambda x, u, w: ca.sqrt(-x[0])": "stage_cost is not finite at the centre of X0",
    "output=lambda x, u, w: u[0] + w[0]": "output does not depend on the state",
    "horizon=0": "horizon must be an integer >= 1, got 0",
    "horizon=2.5": "horizon must be an integer >= 1, got 2.5",
    "dt=0.0": "dt must be positive and finite, got 0.0",
    "dt=-0.5": "dt must be positive and finite, got -0.5",
    "dt=float('inf')": "dt must be positive and finite, got inf",
    "dt=float('nan')": "dt must be positive and finite, got nan",
    "input_bins=PUMP": "input_bins classify 1 input(s), but 2 inputs are declared",
    "sizes=PlantSizes(M=10)": "sizes.M + max(sizes.m_values) must be <= horizon = 20",
}


def test_every_bad_plant_is_refused_before_any_solve_in_one_line(tmp_path, user_plant):
    from flows.cli import app

    source = EXAMPLE.read_text() + "\nimport dataclasses\n\nTWO_TANKS = dataclasses.replace(TWO_TANKS, {change})\n"
    runner = CliRunner()
    for i, (change, message) in enumerate(BAD_PLANTS.items()):
        module = f"bad_plant_{i}"
        (user_plant / f"{module}.py").write_text(source.format(change=change))
        store = tmp_path / f"{module}.zarr"
        args = ["generate", "--model", f"{module}:TWO_TANKS", "--store", str(store), "--n-scenarios", "2"]
        result = runner.invoke(app, [*args, "--seed", "0"])
        assert result.exit_code == 2, (change, result.output)
        lines = result.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("invalid generate config: model: "), (change, result.output)
        assert message in lines[0], (change, lines[0])
        assert not store.exists(), change
    # reproduce refuses the same way, before any store exists.
    result = runner.invoke(app, ["reproduce", "--model", "bad_plant_0:TWO_TANKS", "--out", str(tmp_path / "r")])
    assert result.exit_code == 2 and BAD_PLANTS[next(iter(BAD_PLANTS))] in result.output, result.output
    assert not (tmp_path / "r").exists()
