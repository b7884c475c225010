"""GenerateConfig: the flow's one parameter, its UI form and its early failures."""

import pytest
from pydantic import ValidationError

from flows.config import EXECUTION_FIELDS, GenerateConfig, available_cores
from flows.generate import generate, task_runner_for
from optimal_control.campaign import CampaignSpec


def test_campaign_is_the_content_alone():
    config = GenerateConfig(
        model="van_der_pol",
        n_scenarios=12,
        seed=3,
        horizon=20,
        store="s3://bucket/c.zarr",
        chunk_size=4,
        workers=2,
        storage_options={"anon": True},
    )
    spec = CampaignSpec(model="van_der_pol", n_scenarios=12, seed=3, horizon=20)
    assert config.campaign == spec and config.campaign.to_json() == spec.to_json()
    assert set(GenerateConfig.model_fields) == set(CampaignSpec.model_fields) | set(EXECUTION_FIELDS)


def test_defaults():
    config = GenerateConfig()
    assert (config.store, config.chunk_size, config.workers, config.dask_address, config.storage_options) == (
        "runs/campaign.zarr",
        8,
        None,
        None,
        None,
    )
    assert config.n_workers == available_cores() >= 1


@pytest.mark.parametrize(
    ("fields", "named"),
    [
        ({"chunk_size": 0}, "chunk_size"),
        ({"workers": 0}, "workers"),
        ({"n_scenarios": 0}, "n_scenarios"),
        ({"store": "  "}, "store"),
        ({"dask_address": "tcp://"}, "dask_address"),
        ({"dask_address": "tcp://a:1", "workers": 2}, "workers"),
        ({"model": "no_such_plant"}, "model"),
        ({"model": "van_der_pol", "w_sigma": [0.1, 0.2]}, "w_sigma"),
        ({"chunksize": 4}, "chunksize"),
    ],
)
def test_bad_values_fail_naming_the_field(fields, named):
    with pytest.raises(ValidationError, match=named):
        GenerateConfig(**fields)


def test_prefect_form_has_a_default_and_a_description_for_every_field():
    schema = generate.parameters.model_dump()
    assert list(schema["properties"]) == ["config"]
    form = schema["definitions"]["GenerateConfig"]["properties"]
    assert set(form) == set(GenerateConfig.model_fields)
    # the campaign comes first in the form, the execution fields after it
    assert list(form)[: len(CampaignSpec.model_fields)] == list(CampaignSpec.model_fields)
    for name, field in form.items():
        assert field.get("description"), name
        # An empty default (None) shows as an empty field, not as null (flows/forms.py).
        empty = GenerateConfig.model_fields[name].default is None
        assert ("default" in field) != empty or "anyOf" in field, name
    assert "default" not in form["horizon"] and form["horizon"]["type"] == "integer"
    assert form["chunk_size"]["default"] == 8 and form["chunk_size"]["minimum"] == 1


def test_task_runner_follows_the_config():
    local = task_runner_for(GenerateConfig(workers=3))
    assert local.address is None and local.cluster_kwargs["n_workers"] == 3
    assert local.cluster_kwargs["threads_per_worker"] == 1 and local.cluster_kwargs["processes"]
    remote = task_runner_for(GenerateConfig(dask_address="tcp://10.0.0.1:8786"))
    assert remote.address == "tcp://10.0.0.1:8786"


def test_ui_parameters_validate_into_the_config():
    """A run from the UI or a deployment sends JSON; Prefect validates it before the run."""
    from prefect.exceptions import ParameterTypeError

    parameters = generate.validate_parameters(
        {"config": {"model": "van_der_pol", "n_scenarios": 6, "horizon": 20, "chunk_size": 2}}
    )
    assert isinstance(parameters["config"], GenerateConfig)
    assert parameters["config"].campaign.n_scenarios == 6
    with pytest.raises(ParameterTypeError, match="chunk_size"):
        generate.validate_parameters({"config": {"chunk_size": 0}})
