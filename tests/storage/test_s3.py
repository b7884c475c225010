"""The store's contract on every location (local disk and S3-compatible object storage,
against a local S3 server, moto_server): what is written is what is read, resume state
lives in the store, a mismatched resume is refused."""

from dataclasses import fields

import numpy as np
import pytest
import xarray as xr

from optimal_control.campaign import CampaignSpec
from storage.store import ChunkResults, StoreConfigMismatch, TrajectoryStore
from storage.training import derive_training_set
from tasks.solving import solve_scenarios
from tests.storage.conftest import SMALL

SPEC = CampaignSpec(**{**SMALL, "n_scenarios": 6})


@pytest.fixture(scope="module")
def solved():
    """Every scenario solved once, so each location is written the very same results
    (a re-solve would differ in the measured solve_time)."""
    return solve_scenarios(SPEC, np.arange(SPEC.n_scenarios))


def _rows(results: ChunkResults, start: int, stop: int) -> ChunkResults:
    return ChunkResults(**{f.name: getattr(results, f.name)[start:stop] for f in fields(results) if f.name != "draws"})


def _written(url: str, results: ChunkResults, storage_options) -> TrajectoryStore:
    store = TrajectoryStore.open_or_create(url, SPEC, chunk_size=4, storage_options=storage_options)
    assert store.pending_chunks() == [0, 1]
    store.write_chunk(1, _rows(results, *store.chunk_bounds(1)))
    # Resume state lives in the store: a fresh handle sees what is left.
    fresh = TrajectoryStore(url, storage_options)
    assert fresh.pending_chunks() == [0]
    assert fresh.counts()["pending"] == 4 and fresh.done_chunks() == {1}  # one listing of the index
    store.write_chunk(0, _rows(results, *store.chunk_bounds(0)))
    return store


@pytest.fixture(scope="module")
def on_local_disk(solved, tmp_path_factory):
    url = str(tmp_path_factory.mktemp("reference") / "reference.zarr")
    return xr.open_zarr(_written(url, solved, None).url, zarr_format=3).load()


def test_a_campaign_written_anywhere_reads_back_identically(location, solved, on_local_disk):
    store = _written(location.url("vdp"), solved, location.storage_options)
    read = xr.open_zarr(store.url, zarr_format=3, storage_options=location.storage_options).load()
    xr.testing.assert_identical(read, on_local_disk)
    assert store.pending_chunks() == []
    assert len(derive_training_set(read, 2, 5)) == 6 * 5


def test_a_mismatched_resume_is_refused_anywhere(location):
    url = location.url("refuse")
    TrajectoryStore.create(url, SPEC, chunk_size=2, storage_options=location.storage_options)
    with pytest.raises(StoreConfigMismatch, match="seed: stored 4, given 5"):
        TrajectoryStore.open_or_create(
            url, CampaignSpec(**{**SMALL, "n_scenarios": 6, "seed": 5}), 2, storage_options=location.storage_options
        )
