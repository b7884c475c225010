"""The store on S3-compatible object storage, against a local S3 server (moto_server)."""

import numpy as np
import pytest
import xarray as xr

from optimal_control.campaign import CampaignSpec
from storage.store import StoreConfigMismatch, TrajectoryStore
from storage.training import derive_training_set
from tasks.solving import solve_chunk
from tests.storage.conftest import SMALL


def test_a_campaign_round_trips_through_s3(bucket, tmp_path):
    spec = CampaignSpec(**{**SMALL, "n_scenarios": 6})
    url = "s3://campaigns/vdp.zarr"
    store = TrajectoryStore.open_or_create(url, spec, chunk_size=3, storage_options=bucket)
    assert store.pending_chunks() == [0, 1]
    solve_chunk(url, 0, storage_options=bucket)
    assert store.pending_chunks() == [1]  # resume state lives in the bucket
    assert store.counts()["pending"] == 3 and store.done_chunks() == {0}  # one listing of the index
    solve_chunk(url, 1, storage_options=bucket)
    remote = xr.open_zarr(url, storage_options=bucket)
    # The same campaign on local disk is the same data.
    local_url = str(tmp_path / "vdp.zarr")
    TrajectoryStore.create(local_url, spec, chunk_size=3)
    solve_chunk(local_url, 0)
    solve_chunk(local_url, 1)
    local = xr.open_zarr(local_url)
    for name in ("x", "u", "y", "cost", "status", "w"):
        np.testing.assert_array_equal(remote[name].values, local[name].values)
    assert len(derive_training_set(remote, 2, 5)) == 6 * 5


def test_mismatched_resume_on_s3_is_refused(bucket):
    spec = CampaignSpec(**{**SMALL, "n_scenarios": 4})
    url = "s3://campaigns/refuse.zarr"
    TrajectoryStore.create(url, spec, chunk_size=2, storage_options=bucket)
    with pytest.raises(StoreConfigMismatch, match="seed: stored 4, given 5"):
        TrajectoryStore.open_or_create(
            url, CampaignSpec(**{**SMALL, "n_scenarios": 4, "seed": 5}), 2, storage_options=bucket
        )
