"""Relabel stores: the campaign contract plus what identifies a relabel (round, controller,
switch time, applied inputs), resumable, and derivable together with their campaign."""

import json

import numpy as np
import pytest
import xarray as xr

from closed_loop.simulation import simulate_closed_loop
from optimal_control.campaign import CampaignSpec, RelabelCampaignSpec, RelabelSpec
from optimal_control.relabel import applied_digest
from plants.sampling import draw_scenarios
from storage.store import StoreConfigMismatch, TrajectoryStore
from storage.training import derive_training_set, derive_training_sets
from tasks.solving import solve_chunk
from tests.storage.conftest import SMALL, tree_digest, without_chunking

SWITCH_TIMES = [4, 9, 15]
CLOUD = CampaignSpec(**{**SMALL, "seed": 1234, "n_scenarios": 4}).resolved()


def _feedback(windows):
    """An output feedback that is not the optimum: a saturated proportional law."""
    return np.clip(-0.8 * windows[:, :1], -1.0, 1.0)


def _relabel(applied, controller="proportional 0.8"):
    relabel = RelabelSpec(
        round=1,
        controller=controller,
        cloud_size=CLOUD.n_scenarios,
        switch_times=SWITCH_TIMES,
        applied_digest=applied_digest(applied),
    )
    return RelabelCampaignSpec(
        **{**CLOUD.model_dump(), "n_scenarios": CLOUD.n_scenarios * len(SWITCH_TIMES), "relabel": relabel}
    )


@pytest.fixture(scope="module")
def closed_loop():
    draws = draw_scenarios(CLOUD.plant, CLOUD.seed, np.arange(CLOUD.n_scenarios))
    return simulate_closed_loop(CLOUD.plant, _feedback, draws.x0, draws.w, M=0, horizon=CLOUD.horizon)


def _solved(url, spec, applied, chunk_size):
    store = TrajectoryStore.open_or_create(url, spec, chunk_size, applied=applied)
    for chunk in store.pending_chunks():
        solve_chunk(url, chunk)
    return store


@pytest.fixture(scope="module")
def relabel_store(tmp_path_factory, closed_loop):
    url = str(tmp_path_factory.mktemp("relabel") / "round1.zarr")
    return _solved(url, _relabel(closed_loop.u), closed_loop.u, chunk_size=5)


def test_a_relabel_store_passes_through_the_visited_states_and_says_what_it_relabels(relabel_store, closed_loop):
    ds = xr.open_zarr(relabel_store.url, zarr_format=3).load()
    assert ds.sizes["scenario"] == CLOUD.n_scenarios * len(SWITCH_TIMES)
    assert int(ds["status"].isin([1, 2]).sum()) == ds.sizes["scenario"]
    config = json.loads(ds.attrs["campaign_config"])
    assert config["relabel"]["round"] == 1 and config["relabel"]["switch_times"] == SWITCH_TIMES
    np.testing.assert_array_equal(ds["source_scenario"], np.repeat(np.arange(4), 3))
    np.testing.assert_array_equal(ds["switch_time"], np.tile(SWITCH_TIMES, 4))
    for row in range(ds.sizes["scenario"]):
        source, k = int(ds["source_scenario"][row]), int(ds["switch_time"][row])
        np.testing.assert_array_equal(ds["applied_u"].values[row, :-1], closed_loop.u[source])
        np.testing.assert_array_equal(ds["u"].values[row, :k], closed_loop.u[source, :k])
        np.testing.assert_allclose(ds["x"].values[row, : k + 1], closed_loop.x[source, : k + 1], rtol=0, atol=1e-12)
        np.testing.assert_allclose(ds["y"].values[row, : k + 1], closed_loop.y[source, : k + 1], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(ds["x0"].values[row], closed_loop.x[source, 0])
        # Optimal from k on: never worse than the controller's own continuation.
        assert float(ds["cost"][row]) <= closed_loop.cost[source] + 1e-9


def test_a_relabel_store_does_not_depend_on_its_chunking(relabel_store, closed_loop, tmp_path):
    other = _solved(str(tmp_path / "other.zarr"), _relabel(closed_loop.u), closed_loop.u, chunk_size=2)
    a = without_chunking(relabel_store.dataset().drop_vars("solve_time")).load()
    b = without_chunking(other.dataset().drop_vars("solve_time")).load()
    xr.testing.assert_identical(a, b)


def test_resuming_with_another_controllers_inputs_is_refused_and_writes_nothing(relabel_store, closed_loop):
    before = tree_digest(relabel_store.url)
    other = closed_loop.u.copy()
    other[0, 0] = -other[0, 0] if other[0, 0] != 0 else 0.5
    with pytest.raises(StoreConfigMismatch, match="applied_digest"):
        TrajectoryStore.open_or_create(relabel_store.url, _relabel(other), 5, applied=other)
    with pytest.raises(ValueError, match="applied: these inputs do not match"):
        TrajectoryStore.create(relabel_store.url + "-new", _relabel(closed_loop.u), 5, applied=other)
    assert tree_digest(relabel_store.url) == before


def _naive_relabel_samples(ds, M, m):
    features, targets, ks = [], [], []
    horizon = ds.sizes["time"] - 1
    for row in range(ds.sizes["scenario"]):
        y, u, k_j = ds["y"].values[row], ds["u"].values[row], int(ds["switch_time"][row])
        for k in range(max(k_j, M), min(k_j + m, horizon)):
            features.append([value for lag in range(M + 1) for value in y[k - lag]])
            targets.append(u[k])
            ks.append(k)
    return np.array(features), np.array(targets), np.array(ks)


@pytest.mark.parametrize("M, m", [(0, 1), (3, 5), (6, 10), (2, 18)])
def test_relabel_samples_are_the_windows_after_each_switch(relabel_store, M, m):
    ds = relabel_store.dataset().load()
    derived = derive_training_set(ds, M, m, targets="inputs")
    features, targets, ks = _naive_relabel_samples(ds, M, m)
    np.testing.assert_array_equal(derived.features, features)
    np.testing.assert_array_equal(derived.targets, targets)
    np.testing.assert_array_equal(derived.k, ks)


def test_derivation_over_several_rounds_equals_the_concatenation_of_each(
    solved_store, relabel_store, closed_loop, tmp_path
):
    second = _solved(
        str(tmp_path / "round2.zarr"),
        _relabel(closed_loop.u[::-1].copy(), "reversed"),
        closed_loop.u[::-1].copy(),
        chunk_size=4,
    )
    datasets = [solved_store.dataset().load(), relabel_store.dataset().load(), second.dataset().load()]
    union = derive_training_sets(datasets, 3, 6, targets="inputs")
    parts = [derive_training_set(ds, 3, 6, targets="inputs") for ds in datasets]
    np.testing.assert_array_equal(union.features, np.concatenate([p.features for p in parts]))
    np.testing.assert_array_equal(union.targets, np.concatenate([p.targets for p in parts]))
    np.testing.assert_array_equal(union.k, np.concatenate([p.k for p in parts]))
    np.testing.assert_array_equal(union.store, np.repeat([0, 1, 2], [len(p) for p in parts]))
    assert len(np.unique(union.groups)) == sum(len(np.unique(p.scenario)) for p in parts)
