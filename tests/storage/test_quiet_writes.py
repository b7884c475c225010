"""zarr's warning about consolidated metadata (not in the v3 spec yet) is silenced around
the project's own writes only, never for the whole process."""

import warnings

import pytest
import xarray as xr

from optimal_control.campaign import CampaignSpec
from storage.store import TrajectoryStore
from tasks.solving import solve_chunk


def test_the_store_writes_quietly_and_leaves_the_process_filters_alone(tmp_path):
    before = list(warnings.filters)
    spec = CampaignSpec(model="van_der_pol", n_scenarios=4, seed=1, horizon=10)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any warning of a write fails the test
        store = TrajectoryStore.create(str(tmp_path / "quiet.zarr"), spec, chunk_size=2)
        solve_chunk(store.url, 0)
        assert warnings.filters[0][0] == "error", "a write changed the filters it was called under"
    assert warnings.filters == before
    # The control: the same kind of write outside the project warns, so the check above can fail.
    with warnings.catch_warnings(), pytest.warns(UserWarning, match="Consolidated metadata"):
        warnings.simplefilter("always")
        xr.Dataset({"a": ("x", [1.0, 2.0])}).to_zarr(tmp_path / "plain.zarr", zarr_format=3)
