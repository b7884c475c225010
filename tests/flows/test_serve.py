"""`mpc-factory serve` against a real `prefect server start`: deployments, a run created
through the API with custom parameters (what the UI's run button does), the nightly cron."""

from __future__ import annotations

import xarray as xr

from tests.flows.conftest import NIGHTLY_CRON, TIMEZONE


def test_every_flow_is_deployed_with_a_form(served):
    _, deployments, _ = served
    for name, deployment in deployments.items():
        schema = deployment.parameter_openapi_schema
        assert "config" in schema["properties"], name
    generate = deployments["generate/generate"]
    assert generate.parameters["config"]["store"].startswith(str(served[0]))


def _form_fields(schema: dict):
    """(config, field name, field schema) of every field of every config in a form."""
    for config, definition in schema.get("definitions", {}).items():
        for name, field in definition.get("properties", {}).items():
            yield config, name, field


def test_every_form_speaks_to_a_control_engineer(served):
    """The forms as the UI receives them from the API: titles of the table (not pydantic's
    capitalised names), no 'T | None' toggle but for the Slurm section, the plant a choice,
    and every deployment's defaults valid against its own form (the server checks runs
    against it)."""
    import json
    import subprocess
    import sys

    from prefect.utilities.schema_tools.validation import validate

    from flows.forms import FORM_TITLES

    # The plants a fresh process registers (this one may hold plants earlier tests registered).
    listed = subprocess.run(
        [
            sys.executable,
            "-c",
            "import json; from plants.model import available_models; print(json.dumps(available_models()))",
        ],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    builtin = set(json.loads(listed.stdout.strip().splitlines()[-1]))
    assert {"parallel_reactor", "cstr", "van_der_pol"} <= builtin
    _, deployments, _ = served
    for deployment_name, deployment in deployments.items():
        schema = deployment.parameter_openapi_schema
        for config, name, field in _form_fields(schema):
            where = f"{deployment_name}: {config}.{name}"
            assert field.get("title") == FORM_TITLES[name], where
            if "anyOf" in field:
                assert any("$ref" in branch for branch in field["anyOf"]), where
        models = [field for _, name, field in _form_fields(schema) if name == "model"]
        for field in models:
            assert builtin <= set(field["enum"]), deployment_name
            assert field["default"] in field["enum"], deployment_name
        validate(deployment.parameters, schema, raise_on_error=True)
    generate = deployments["generate/generate"].parameter_openapi_schema["definitions"]["GenerateConfig"]
    assert generate["properties"]["horizon"] == {
        "title": "Horizon N (steps)",
        "type": "integer",
        "minimum": 1,
        "maximum": 100_000,
        "description": generate["properties"]["horizon"]["description"],
    }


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
