"""The aggregate flow on small van der Pol campaigns, on a real Dask LocalCluster and the
session's Prefect server: rounds of relabels, refits and scores; an interrupted round
resumes; results do not depend on chunking or workers."""

import json

import numpy as np
import pytest
import xarray as xr
import zarr

from optimal_control.campaign import CampaignSpec
from storage import schema
from storage.store import TrajectoryStore
from tasks.solving import solve_chunk
from tests.flows.conftest import comparable
from tests.storage.conftest import tree_digest

HORIZON = 30
ROUNDS = dict(M=2, m=10, rounds=2, cloud_size=4, switch_stride=8, chunk_size=4)


def _campaign(url, **fields):
    store = TrajectoryStore.open_or_create(url, CampaignSpec(model="van_der_pol", horizon=HORIZON, **fields), 8)
    for chunk in store.pending_chunks():
        solve_chunk(url, chunk)
    return url


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    root = tmp_path_factory.mktemp("aggregate-stores")
    return {
        "train_store": _campaign(str(root / "train.zarr"), n_scenarios=24, seed=1),
        "ideal_store": _campaign(str(root / "ideal.zarr"), n_scenarios=10, seed=2),
        "nominal_store": _campaign(str(root / "nominal.zarr"), n_scenarios=10, seed=2, nominal_w=True),
    }


def _run(stores, out, **overrides):
    from flows.aggregate import AggregateConfig, aggregate

    config = AggregateConfig(**stores, out=str(out), **{**ROUNDS, "workers": 2, **overrides})
    state = aggregate(config, return_state=True)
    assert state.is_completed(), state.message
    return state.result()


def _comparable(out) -> xr.Dataset:
    """The results without what may differ between executions: wall times, and the config
    (it names the output directory, the chunking, the workers)."""
    timings = ["relabel_solve_seconds", "fit_seconds", "round_seconds"]
    ds = xr.open_zarr(str(out / "aggregate.zarr"), zarr_format=3).drop_vars(timings).load()
    ds.attrs.pop("config")
    return ds


@pytest.fixture(scope="module")
def reference(prefect_server, stores, tmp_path_factory):
    out = tmp_path_factory.mktemp("aggregate") / "reference"
    return out, _run(stores, out)


def test_each_round_relabels_the_visited_states_refits_and_scores(reference):
    out, summary = reference
    results = _comparable(out)
    assert results.sizes == {"seed": 1, "round": 3, "scenario": 10}
    assert np.isfinite(results["cost"]).all()
    switches = json.loads(results.attrs["switch_times"])
    assert switches == [8, 16, 24]
    np.testing.assert_array_equal(results["relabel_solves"].values[0], [0, 12, 12])
    samples = results["samples"].values[0]
    assert samples[0] == 24 * 10 and samples[1] > samples[0] and samples[2] > samples[1]
    for r in (1, 2):
        relabel = xr.open_zarr(str(out / "stores" / "seed0" / f"round{r}.zarr"), zarr_format=3)
        config = json.loads(relabel.attrs["campaign_config"])["relabel"]
        assert config["round"] == r and config["switch_times"] == switches
        assert int(relabel["status"].isin([1, 2]).sum()) == 12
        # What the round's relabels added: per relabel, min(m, N - k) samples after its switch.
        assert samples[r] - samples[r - 1] == 4 * sum(min(10, HORIZON - k) for k in switches)
    # Round 1's controller is round 0's refitted on more data: its inputs differ from round 0's.
    assert not np.array_equal(results["cost"].values[0, 0], results["cost"].values[0, 1])
    report = (out / "aggregate.md").read_text()
    assert "| 2 |" in report and (out / "aggregate_gap.png").stat().st_size > 0
    assert [row["round"] for row in summary["rounds"]] == [0, 1, 2]


def test_an_interrupted_round_resumes_to_the_same_results(reference, stores, tmp_path):
    out, _ = reference
    resumed = tmp_path / "resumed"
    _run(stores, resumed)
    # A run killed in round 2: two of its three chunks not committed (no commit mark in the
    # work-unit index, status pending, the data half-written), no results yet.
    round2 = resumed / "stores" / "seed0" / "round2.zarr"
    group = zarr.open_group(str(round2), mode="r+")
    group["status"][:8] = 0
    group["x"][:8] = np.nan
    for unit in (0, 1):
        (round2 / schema.WORK_UNIT_INDEX / f"c.{unit}.0").unlink()
    round1_before = tree_digest(resumed / "stores" / "seed0" / "round1.zarr")
    (resumed / "aggregate.zarr").rename(resumed / "stale.zarr")
    _run(stores, resumed)
    assert tree_digest(resumed / "stores" / "seed0" / "round1.zarr") == round1_before  # nothing re-solved there
    xr.testing.assert_identical(_comparable(resumed), _comparable(out))
    xr.testing.assert_identical(comparable(round2), comparable(out / "stores" / "seed0" / "round2.zarr"))


def test_results_do_not_depend_on_chunking_or_workers(reference, stores, tmp_path):
    out, _ = reference
    other = tmp_path / "other"
    _run(stores, other, chunk_size=5, workers=1)
    xr.testing.assert_identical(_comparable(other), _comparable(out))
