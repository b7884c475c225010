import json
import subprocess
import sys

import numpy as np
import pytest
import xarray as xr
from xarray.testing import assert_identical

from optimal_control.campaign import CampaignSpec
from storage import schema
from storage.store import StoreConfigMismatch, TrajectoryStore, _template
from tasks.solving import solve_chunk, solve_scenarios
from tests.storage.conftest import SMALL, tree_digest


def test_template_round_trip_is_identical(tmp_path, small_spec):
    url = str(tmp_path / "t.zarr")
    store = TrajectoryStore.create(url, small_spec, chunk_size=4)
    expected, _ = _template(small_spec, 4)
    assert_identical(store.dataset().load(), expected.compute())
    assert store.counts() == {"pending": 10, "solved": 0, "solved_on_fallback": 0, "failed": 0}
    assert store.pending_chunks() == [0, 1, 2]


def test_written_chunks_round_trip_identically(tmp_path, small_spec):
    url = str(tmp_path / "t.zarr")
    store = TrajectoryStore.create(url, small_spec, chunk_size=4)
    expected, _ = _template(small_spec, 4)
    expected = expected.compute().copy(deep=True)  # dask fills are read-only broadcasts
    results = solve_scenarios(small_spec, np.arange(4, 8))
    store.write_chunk(1, results)
    expected["u"].values[4:8, :-1] = results.u
    for name in (
        "x",
        "y",
        "cost",
        "status",
        "iterations",
        "solve_time",
        "attempts",
        "ipopt_status",
        "start",
        "start_cost_spread",
    ):
        expected[name].values[4:8] = getattr(results, name)
    # The unit's plan, drawn again from (seed, id), and its index entry, the commit mark.
    draws = store.scenario_draws(4, 8)
    expected["x0"].values[4:8], expected["w"].values[4:8] = draws.x0, draws.w
    expected["w_redraws"].values[4:8] = draws.w_redraws
    expected[schema.WORK_UNIT_INDEX].values[1] = [np.sum(results.status == code) for code in (1, 2, 3)]
    assert_identical(store.dataset().load(), expected)
    assert store.pending_chunks() == [0, 2]
    assert store.counts()["pending"] == 6


def test_store_contract(solved_store):
    ds = solved_store.dataset()
    assert ds["x"].dims == ("scenario", "time", "state")
    assert ds["u"].dims == ("scenario", "time", "input")
    assert ds["y"].dims == ("scenario", "time", "output")
    assert ds["x0"].dims == ("scenario", "state") and ds["w"].dims == ("scenario", "param")
    for name in ("cost", "status", "iterations", "solve_time"):
        assert ds[name].dims == ("scenario",)
    assert list(ds["state"].values) == ["position", "velocity"]
    assert ds["x"].encoding["chunks"] == (4, 21, 2)
    assert ds.sizes["time"] == SMALL["horizon"] + 1
    np.testing.assert_allclose(ds["time"].values, np.arange(21) * 0.1)
    assert np.all(np.isnan(ds["u"].isel(time=-1).values))
    assert ds["status"].attrs["flag_meanings"].split()[1] == "solved"
    config = json.loads(ds.attrs["campaign_config"])
    assert config["seed"] == 4 and config["horizon"] == 20 and config["dt"] == 0.1
    assert ds.attrs["model"] == "van_der_pol"
    assert "casadi" in json.loads(ds.attrs["written_by"])
    assert solved_store.counts()["solved"] + solved_store.counts()["solved_on_fallback"] == 10
    assert solved_store.pending_chunks() == []


def test_plain_xarray_opens_the_store_lazily_without_the_project(solved_store):
    script = f"""
import sys, xarray as xr
ds = xr.open_zarr({solved_store.url!r})
assert ds['x'].dims == ('scenario', 'time', 'state'), ds['x'].dims
assert type(ds['x'].data).__module__.startswith('dask'), type(ds['x'].data)
assert not any(m.split('.')[0] in ('control', 'storage', 'tasks', 'flows') for m in sys.modules)
flags = dict(zip(ds.status.flag_values, ds.status.flag_meanings.split()))
print(sum(flags[int(s)] == 'solved' for s in ds.status.values))
"""
    out = subprocess.run([sys.executable, "-I", "-c", script], capture_output=True, text=True, cwd="/")
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) == int(np.sum(solved_store.status() == schema.SOLVED))


def test_resume_with_the_same_config_opens_the_store(solved_store, small_spec):
    before = tree_digest(solved_store.url)
    again = TrajectoryStore.open_or_create(solved_store.url, small_spec, chunk_size=4)
    assert again.pending_chunks() == []
    assert tree_digest(solved_store.url) == before


@pytest.mark.parametrize(
    "change, field",
    [
        ({"seed": 5}, "seed"),
        ({"horizon": 30}, "horizon"),
        ({"nominal_w": True}, "nominal_w"),
        ({"n_scenarios": 12}, "n_scenarios"),
        ({"ipopt_options": {"tol": 1e-6}}, "ipopt_options"),
    ],
)
def test_resume_with_another_config_is_refused_without_writing(solved_store, change, field):
    before = tree_digest(solved_store.url)
    other = CampaignSpec(**{**SMALL, **change})
    with pytest.raises(StoreConfigMismatch, match=rf"{field}: stored .*, given .*nothing was written"):
        TrajectoryStore.open_or_create(solved_store.url, other, chunk_size=4)
    assert tree_digest(solved_store.url) == before


def test_resume_with_another_chunk_size_is_refused_without_writing(solved_store, small_spec):
    before = tree_digest(solved_store.url)
    with pytest.raises(StoreConfigMismatch, match="chunk_size: store .* is chunked by 4"):
        TrajectoryStore.open_or_create(solved_store.url, small_spec, chunk_size=5)
    assert tree_digest(solved_store.url) == before


def test_create_refuses_an_existing_store(solved_store, small_spec):
    before = tree_digest(solved_store.url)
    with pytest.raises(FileExistsError):
        TrajectoryStore.create(solved_store.url, small_spec, chunk_size=4)
    assert tree_digest(solved_store.url) == before


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"n_scenarios": 0}, "n_scenarios"),
        ({"seed": -1}, "seed"),
        ({"horizon": 0}, "horizon"),
        ({"dt": 0.0}, "dt"),
        ({"w_sigma": [0.1, 0.2]}, "w_sigma: model 'van_der_pol' has 1"),
        ({"model": "nope"}, "model: unknown model 'nope'"),
        ({"bogus": 1}, "bogus"),
    ],
)
def test_bad_campaign_config_is_rejected_early(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CampaignSpec(**{**SMALL, **kwargs})


def test_bad_chunk_size_and_chunk_index_are_rejected(tmp_path, solved_store, small_spec):
    with pytest.raises(ValueError, match="chunk_size: must be an integer >= 1"):
        TrajectoryStore.create(str(tmp_path / "x.zarr"), small_spec, chunk_size=0)
    assert not (tmp_path / "x.zarr").exists()
    with pytest.raises(ValueError, match=r"chunk_index: must be in \[0, 2\]"):
        solved_store.chunk_bounds(3)


def test_opening_a_missing_store_names_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="no campaign store at"):
        TrajectoryStore(str(tmp_path / "missing.zarr"))


def test_failed_scenarios_are_marked_and_stay_nan(tmp_path):
    spec = CampaignSpec(
        **{**SMALL, "n_scenarios": 3, "ipopt_options": {"max_iter": 1}, "fatrop_options": {"max_iter": 1}}
    )
    url = str(tmp_path / "failing.zarr")
    store = TrajectoryStore.create(url, spec, chunk_size=3)
    summary = solve_chunk(url, 0)
    assert summary["failed"] == 3
    ds = store.dataset()
    assert np.all(ds["status"].values == schema.FAILED)
    # fatrop, then the IPOPT rescue from the same guess, then IPOPT's fallback
    assert np.all(np.isnan(ds["x"].values)) and np.all(ds["attempts"].values == 3)
    assert np.all(ds["start"].values == -1)
    assert store.pending_chunks() == []
    assert ds["ipopt_status"].values[0] == schema.ipopt_status_code("Maximum_Iterations_Exceeded")


def test_fsspec_url(tmp_path, small_spec):
    url = f"file://{tmp_path}/remote.zarr"
    store = TrajectoryStore.open_or_create(url, CampaignSpec(**{**SMALL, "n_scenarios": 2}), 2)
    solve_chunk(url, 0)
    assert store.counts()["pending"] == 0
    assert xr.open_zarr(url).sizes["scenario"] == 2


def test_resuming_a_store_of_another_schema_is_refused_and_writes_nothing(tmp_path, small_spec):
    import zarr

    url = str(tmp_path / "old.zarr")
    TrajectoryStore.create(url, small_spec, chunk_size=4)
    zarr.open_group(url, mode="r+").attrs["schema_version"] = schema.SCHEMA_VERSION - 1
    before = tree_digest(tmp_path / "old.zarr")
    with pytest.raises(
        StoreConfigMismatch, match=f"schema_version: .* written with schema {schema.SCHEMA_VERSION - 1}"
    ):
        TrajectoryStore.open_or_create(url, small_spec, chunk_size=4)
    assert tree_digest(tmp_path / "old.zarr") == before
    assert TrajectoryStore(url).dataset().sizes["scenario"] == 10  # still readable
