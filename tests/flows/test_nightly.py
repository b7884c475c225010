import datetime as dt

import pytest

from flows.config import GenerateConfig
from flows.deployments import build_deployments
from flows.nightly import nightly_campaign


def test_each_night_gets_its_own_store_and_cloud():
    config = GenerateConfig(store="runs/nightly/{date}.zarr", seed=5, n_scenarios=10)
    monday = nightly_campaign(config, dt.date(2026, 12, 14))
    tuesday = nightly_campaign(config, dt.date(2026, 12, 15))
    assert monday.store == "runs/nightly/2026-12-14.zarr" and monday.seed == 5 + 20261214
    assert tuesday.store != monday.store and tuesday.seed == monday.seed + 1
    assert nightly_campaign(config, dt.date(2026, 12, 14)) == monday  # a re-run resumes


def test_a_nightly_store_without_a_date_is_rejected():
    with pytest.raises(ValueError, match=r"store: a nightly store URL must contain \{date\}"):
        nightly_campaign(GenerateConfig(store="runs/fixed.zarr"), dt.date(2026, 1, 1))


def test_nightly_deployment_defaults_and_overrides(tmp_path):
    deployments = {
        d.name: d
        for d in build_deployments(
            store_root=str(tmp_path),
            nightly_cron="0 3 * * 1-5",
            timezone="Europe/Paris",
            nightly_overrides={"n_scenarios": 64, "model": "van_der_pol"},
        )
    }
    nightly = deployments["generate-nightly"]
    assert nightly.schedules[0].schedule.cron == "0 3 * * 1-5"
    assert nightly.schedules[0].schedule.timezone == "Europe/Paris"
    config = nightly.parameters["config"]
    assert config["store"] == f"{tmp_path}/nightly/{{date}}.zarr"
    assert config["n_scenarios"] == 64 and config["model"] == "van_der_pol"
    assert set(deployments) == {"generate", "generate-nightly", "sweep", "reproduce", "aggregate"}
