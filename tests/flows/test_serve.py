"""`mpc-factory serve` against a real `prefect server start`: deployments, a run created
through the API with custom parameters (what the UI's run button does), the nightly cron."""

from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest
import xarray as xr

from tests.prefect_server import BIN

NIGHTLY_CRON, TIMEZONE = "30 1 * * *", "Europe/Paris"


def _client():
    from prefect.client.orchestration import get_client

    return get_client(sync_client=True)


def _wait_for_deployments(names, timeout=120.0):
    deadline = time.monotonic() + timeout
    while True:
        try:
            with _client() as client:
                return {name: client.read_deployment_by_name(name) for name in names}
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(1.0)


@pytest.fixture(scope="module")
def served(prefect_server, tmp_path_factory):
    """`mpc-factory serve` in the background, reporting to the session's server."""
    root = tmp_path_factory.mktemp("served-stores")
    log_path = root / "serve.log"
    env = {**os.environ, "PREFECT_API_URL": prefect_server, "MPC_FACTORY_STORE_ROOT": str(root)}
    env.pop("MPC_FACTORY_DASK_ADDRESS", None)
    with open(log_path, "wb") as log:
        process = subprocess.Popen(
            [str(BIN / "mpc-factory"), "serve", "--nightly-cron", NIGHTLY_CRON, "--timezone", TIMEZONE,
             "--workers", "2"],
            env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
        )
        try:
            deployments = _wait_for_deployments(
                ["generate/generate", "generate-nightly/generate-nightly", "sweep/sweep", "reproduce/reproduce"])
            yield root, deployments, process
        finally:
            os.killpg(process.pid, signal.SIGINT)
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()
    assert process.returncode is not None


def test_every_flow_is_deployed_with_a_form(served):
    _, deployments, _ = served
    for name, deployment in deployments.items():
        schema = deployment.parameter_openapi_schema
        assert "config" in schema["properties"], name
    generate = deployments["generate/generate"]
    assert generate.parameters["config"]["store"].startswith(str(served[0]))


def test_the_nightly_schedule_is_readable_from_the_api(served):
    _, deployments, _ = served
    schedules = deployments["generate-nightly/generate-nightly"].schedules
    assert len(schedules) == 1 and schedules[0].active
    assert schedules[0].schedule.cron == NIGHTLY_CRON
    assert schedules[0].schedule.timezone == TIMEZONE


def test_a_run_created_through_the_api_with_custom_parameters_completes(served):
    from prefect.deployments import run_deployment

    root, deployments, _ = served
    config = dict(deployments["generate/generate"].parameters["config"])
    store = str(root / "from-api.zarr")
    config.update(model="van_der_pol", n_scenarios=12, horizon=20, chunk_size=4, store=store, workers=2)
    flow_run = run_deployment("generate/generate", parameters={"config": config}, timeout=300)
    assert flow_run.state.is_completed(), flow_run.state
    ds = xr.open_zarr(store)
    assert ds.sizes["scenario"] == 12 and int((ds.status == 1).sum()) + int((ds.status == 2).sum()) == 12
