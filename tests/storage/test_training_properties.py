"""Property-based check of the derivation: any chunking of the store and any (M, m) in range
give the samples a direct slice of the trajectories gives."""

import tempfile

import numpy as np
import xarray as xr
from hypothesis import given, settings

from storage import schema
from storage.training import derive_training_set
from tests.strategies import windows_and_chunks

HORIZON = 20  # SMALL's


@settings(max_examples=12, deadline=None)
@given(case=windows_and_chunks(HORIZON))
def test_any_chunking_and_any_window_give_the_direct_slice(solved_store, case):
    M, m, scenario_chunk, time_chunk = case
    ds = xr.open_zarr(solved_store.url).load()
    with tempfile.TemporaryDirectory() as directory:
        url = f"{directory}/rechunked.zarr"
        encoding = {
            name: {
                "chunks": tuple(
                    scenario_chunk if d == "scenario" else time_chunk if d == "time" else s
                    for d, s in zip(ds[name].dims, ds[name].shape, strict=True)
                )
            }
            for name in ds.data_vars
            if ds[name].ndim and ds[name].dtype.kind != "U"
        }
        ds.to_zarr(url, encoding=encoding, zarr_format=3, consolidated=False)
        got = derive_training_set(xr.open_zarr(url, consolidated=False), M, m, targets="inputs")
    solved = np.flatnonzero(np.isin(ds["status"].values, schema.SOLVED_CODES))
    y, u = ds["y"].values, ds["u"].values
    features = [y[s, k - M : k + 1][::-1].reshape(-1) for s in solved for k in range(M, M + m)]
    np.testing.assert_array_equal(got.features, np.array(features))
    np.testing.assert_array_equal(got.targets, np.array([u[s, k] for s in solved for k in range(M, M + m)]))
    np.testing.assert_array_equal(got.scenario, np.repeat(ds["scenario"].values[solved], m))
    np.testing.assert_array_equal(got.k, np.tile(np.arange(M, M + m), solved.size))
