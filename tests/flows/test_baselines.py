"""The baselines flow on a real Dask LocalCluster: every controller on the validation
cloud, whose results do not depend on how the scenarios were chunked or on the workers."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from closed_loop.baselines import IDEAL_REPLAY, REPLAY
from flows.baselines import BaselinesConfig, baselines
from storage.baselines import open_baselines
from tasks.baselines import feedback_names

CELL = dict(M=2, m=8, every=5, dropout_rate=0.2)


@pytest.fixture(scope="module")
def two_chunkings(prefect_server, validation_stores, tmp_path_factory):
    stores = {f"{name}_store": url for name, url in validation_stores.items()}
    runs = {}
    for chunk_size, workers in ((3, 2), (8, 1)):
        out = tmp_path_factory.mktemp(f"baselines-{chunk_size}")
        config = BaselinesConfig(**stores, **CELL, out=str(out), chunk_size=chunk_size, workers=workers)
        runs[chunk_size] = (config, baselines(config))
    return runs


def test_every_controller_is_recorded_per_scenario(two_chunkings, validation_stores):
    config, summary = two_chunkings[3]
    assert summary["chunks"] == 3 and summary["computed"] == 3 and summary["scenarios"] == 8
    ds = open_baselines(summary["results"])
    names = feedback_names(2, 8)
    assert list(ds["controller"].values) == [
        IDEAL_REPLAY,
        REPLAY,
        "nominal NMPC (state, K=5)",
        "CE output NMPC (K=5)",
        names["learned"],
        names["clocked"],
        names["paper_nominal"],
        names["deployable"],
        names["oracle"],
    ]
    assert str(ds["knows"].sel(controller=names["deployable"]).item()) == "outputs only"
    assert str(ds["knows"].sel(controller=names["oracle"]).item()) == "outputs + state, w"
    ideal = xr.open_zarr(validation_stores["ideal"]).load()
    np.testing.assert_array_equal(ds["validation_scenario"].values, ideal["scenario"].values)
    np.testing.assert_array_equal(ds["J_ideal"].values, ideal["cost"].values)
    np.testing.assert_allclose(ds["cost"].sel(controller=IDEAL_REPLAY).values, ideal["cost"].values, rtol=1e-12)
    assert ds.sizes["step"] == 20 and np.all(ds["step_seconds"].values >= 0)
    assert str(ds["knows"].sel(controller=REPLAY).item()) == "outputs + x0"


def test_chunking_and_workers_change_no_result(two_chunkings):
    (_, three), (_, whole) = two_chunkings[3], two_chunkings[8]
    assert whole["chunks"] == 1
    chunked, single = open_baselines(three["results"]), open_baselines(whole["results"])
    xr.testing.assert_identical(chunked.drop_vars("step_seconds"), single.drop_vars("step_seconds"))


def test_every_controller_that_reads_outputs_is_run_again_under_dropouts(two_chunkings):
    from tasks.report import controllers_markdown

    _, summary = two_chunkings[3]
    ds = open_baselines(summary["results"])
    names = feedback_names(2, 8)
    assert ds.attrs["dropout_rate"] == 0.2
    readers = ["CE output NMPC (K=5)", names["learned"], names["clocked"], names["paper_nominal"], names["deployable"]]
    for name in readers:
        assert np.isfinite(ds["cost_under_dropout"].sel(controller=name).values).all(), name
    for name in (IDEAL_REPLAY, REPLAY, "nominal NMPC (state, K=5)", names["oracle"]):
        assert np.isnan(ds["cost_under_dropout"].sel(controller=name).values).all(), name
        assert int(ds["held_steps"].sel(controller=name).sum()) == 0, name
    held = ds["held_steps"].sel(controller=readers)
    assert (held == held.isel(controller=0)).all()  # one sensor: the same readings lost for all
    assert 10 <= int(held.isel(controller=0).sum()) <= 60  # 8 scenarios x 19 readings at 20 %
    assert (ds["cost_under_dropout"].sel(controller=readers) != ds["cost"].sel(controller=readers)).any()
    section = controllers_markdown(ds).split("### Every controller with 20% of its readings lost")[1]
    for name in readers:
        assert f"\n| {name} | {int(held.sel(controller=name).sum())} of 160 | " in section, name
    assert names["oracle"] not in section


def test_a_rerun_reuses_every_recorded_chunk(two_chunkings):
    config, first = two_chunkings[3]
    again = baselines(config)
    assert again["computed"] == 0 and again["reused"] == 3
    xr.testing.assert_identical(open_baselines(again["results"]), open_baselines(first["results"]))


def test_a_chunk_recorded_in_the_older_json_layout_is_computed_again(two_chunkings):
    config, first = two_chunkings[3]
    before = open_baselines(first["results"])
    chunks = Path(config.out) / "chunks"
    recorded = sorted(chunks.glob("*.zarr"))[0]
    shutil.rmtree(recorded)
    (chunks / f"{recorded.stem}.json").write_text(json.dumps({"scenario": [0], "cost": {}}))
    again = baselines(config)
    assert again["computed"] == 1 and again["reused"] == 2
    xr.testing.assert_identical(
        open_baselines(again["results"]).drop_vars("step_seconds"), before.drop_vars("step_seconds")
    )


def test_bad_cell_is_refused_before_any_work(prefect_server, validation_stores, tmp_path):
    stores = {f"{name}_store": url for name, url in validation_stores.items()}
    with pytest.raises(ValueError, match="every"):  # pydantic names the field
        BaselinesConfig(**stores, out=str(tmp_path), every=0)
    with pytest.raises(ValueError, match=r"M \+ m: must be <= N = 20"):
        baselines(BaselinesConfig(**stores, out=str(tmp_path), M=2, m=40))


def test_the_deployable_filter_trusts_exact_outputs_as_designed_and_a_noisy_sensor_as_its_noise():
    """The baselines stage runs the deployable controller as tasks.deployable exports it: the
    design's restarts, the design's 3e-4 on exact outputs, the sensor's std with noise."""
    from flows.baselines import deployable_filter
    from learning.learners import DEPLOYABLE_KALMAN

    stores = {"train_store": "t.zarr", "ideal_store": "i.zarr", "nominal_store": "n.zarr", "out": "o"}
    exact = deployable_filter(BaselinesConfig(**stores))
    assert exact["anchor_steps"] == DEPLOYABLE_KALMAN.anchor_steps
    assert exact["anchor_sigma_y"] == DEPLOYABLE_KALMAN.anchor_sigma_y
    assert deployable_filter(BaselinesConfig(**stores, output_noise=0.005))["anchor_sigma_y"] == 0.005
    assert (
        deployable_filter(BaselinesConfig(**stores, output_noise=0.005, anchor_sigma_y=0.01))["anchor_sigma_y"] == 0.01
    )
    with pytest.raises(ValueError, match="anchor_sigma_y"):
        BaselinesConfig(**stores, anchor_sigma_y=0.0)
