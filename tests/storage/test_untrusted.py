"""Untrusted stores: opening a store never imports code that the store names.

A store is data written by whoever wrote it; a ``module:attr`` model in its config is
imported only when the user names it (a config, a flag) or lists it in
``MPC_FACTORY_TRUSTED_MODELS``.  The module below writes a marker file when imported,
so "never imported" is checked on disk, not only in ``sys.modules``.
"""

import json
import sys
import uuid

import numpy as np
import pytest
from typer.testing import CliRunner

import plants.model as model_registry
from flows.cli import app
from flows.config import GenerateConfig
from optimal_control.campaign import CampaignSpec
from plants.model import TRUSTED_MODELS_ENV, ModelNotAvailable
from storage.store import TrajectoryStore
from storage.training import derive_training_set
from tasks.solving import solve_chunk
from tests.storage.conftest import tree_digest

MARKER_MODULE = """
import pathlib
pathlib.Path({marker!r}).write_text("imported")
from plants.model import get_model
PLANT = get_model("van_der_pol")  # a valid model, so a trusted import can solve
"""


@pytest.fixture
def clean_trust(monkeypatch):
    """No model trusted by other tests, and whatever this test trusts is undone after it."""
    monkeypatch.delenv(TRUSTED_MODELS_ENV, raising=False)
    monkeypatch.setattr(model_registry, "_TRUSTED", set())
    monkeypatch.setattr(model_registry, "_IMPORTED", {})
    monkeypatch.setattr(model_registry, "_SOURCES", {})


@pytest.fixture
def marker_model(tmp_path, monkeypatch, clean_trust):
    """(name, marker path) of a fresh importable module that writes the marker on import."""
    module = f"marker_model_{uuid.uuid4().hex[:12]}"
    marker = tmp_path / f"{module}.imported"
    (tmp_path / f"{module}.py").write_text(MARKER_MODULE.format(marker=str(marker)))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield f"{module}:PLANT", marker
    sys.modules.pop(module, None)


def _store_naming(tmp_path, model_name: str, solved_chunks=(0,)) -> str:
    """A real van_der_pol store whose metadata was then edited to name ``model_name``."""
    url = str(tmp_path / "foreign.zarr")
    store = TrajectoryStore.create(
        url, CampaignSpec(model="van_der_pol", n_scenarios=4, seed=2, horizon=12), chunk_size=2
    )
    for chunk in solved_chunks:
        solve_chunk(url, chunk)
    meta_path = tmp_path / "foreign.zarr" / "zarr.json"
    meta = json.loads(meta_path.read_text())
    config = json.loads(meta["attributes"]["campaign_config"])
    config["model"] = model_name
    meta["attributes"]["campaign_config"] = json.dumps(config, sort_keys=True)
    meta["attributes"]["model"] = model_name
    meta_path.write_text(json.dumps(meta))
    assert store.url == url
    return url


def test_opening_info_and_deriving_never_import_the_named_module(tmp_path, marker_model):
    name, marker = marker_model
    url = _store_naming(tmp_path, name)
    before = tree_digest(url)

    store = TrajectoryStore(url)
    assert store.spec.model == name
    assert store.counts()["pending"] == 2 and store.pending_chunks() == [1]
    ds = store.dataset()
    assert ds.attrs["model"] == name and ds["x"].dims == ("scenario", "time", "state")

    result = CliRunner().invoke(app, ["info", url])
    assert result.exit_code == 0, result.output
    assert name in result.output and "pending" in result.output

    # Windows and raw-input targets need no model; class targets need its bins.
    samples = derive_training_set(ds, 2, 3, targets="inputs")
    assert len(samples) == 2 * 3 and np.all(np.isfinite(samples.features))
    with pytest.raises(ModelNotAvailable, match=rf"model: '{name}' is code to import .*not named by you"):
        derive_training_set(ds, 2, 3)

    assert not marker.exists(), "opening the store imported the module it names"
    assert name.partition(":")[0] not in sys.modules
    assert tree_digest(url) == before


def test_solving_an_untrusted_store_is_refused_clearly_and_writes_nothing(tmp_path, marker_model):
    name, marker = marker_model
    url = _store_naming(tmp_path, name)
    before = tree_digest(url)
    with pytest.raises(ModelNotAvailable, match=rf"{TRUSTED_MODELS_ENV}"):
        solve_chunk(url, 1)
    assert not marker.exists()
    assert tree_digest(url) == before


def test_a_store_naming_an_unregistered_model_opens_for_reading(tmp_path, clean_trust):
    url = _store_naming(tmp_path, "no_such_plant")
    store = TrajectoryStore(url)
    assert store.spec.model == "no_such_plant" and store.counts()["solved"] == 2
    with pytest.raises(ModelNotAvailable, match="model: unknown model 'no_such_plant'"):
        _ = store.spec.plant


def test_the_allow_list_lets_a_named_store_model_load(tmp_path, marker_model, monkeypatch):
    name, marker = marker_model
    url = _store_naming(tmp_path, name)
    monkeypatch.setenv(TRUSTED_MODELS_ENV, f"other:THING, {name}")
    assert solve_chunk(url, 1)["solved"] == 2
    assert marker.exists()


def test_a_config_naming_the_model_trusts_it_for_this_process_and_its_workers(tmp_path, marker_model):
    name, marker = marker_model
    assert not marker.exists()
    config = GenerateConfig(model=name, n_scenarios=2, seed=0, horizon=12, store=str(tmp_path / "s.zarr"))
    assert marker.exists(), "the user named the model: it is imported and checked"
    assert config.campaign.plant.name == "van_der_pol"
    assert model_registry.module_source("van_der_pol") is None, "re-exporting a built-in plant is not its source"
    # Worker processes started after this (a LocalCluster) inherit the permission.
    import os

    assert name in os.environ[TRUSTED_MODELS_ENV].split(",")
