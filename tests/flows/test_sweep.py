"""The sweep flow on a temporary Prefect server and a LocalCluster: derives, never solves."""

import numpy as np
import pytest
import xarray as xr

from flows.sweep import SweepConfig, sweep
from tasks.sweeping import run_cell


@pytest.fixture(scope="module")
def sweep_run(prefect_server, validation_stores, tmp_path_factory):
    results = tmp_path_factory.mktemp("sweep") / "results"
    config = SweepConfig(
        train_store=validation_stores["train"],
        ideal_store=validation_stores["ideal"],
        nominal_store=validation_stores["nominal"],
        results=str(results),
        M=[0, 2],
        m=[4, 8],
        n_q=[8, 16],
        seeds=[0],
        workers=2,
    )
    return config, sweep(config)


def test_sweep_fills_the_grid_without_solving(sweep_run):
    config, summary = sweep_run
    assert summary["cells"] == summary["computed"] == 2 * 2 * 2
    assert summary["solves"] == 0  # counted inside the workers
    ds = xr.open_zarr(summary["results"])
    assert ds["recovered_advantage"].dims == ("M", "m", "n_q", "learner", "seed")
    for name in ("gain_ideal", "gain_learned", "test_accuracy", "J_learned", "J_nominal", "J_ideal"):
        assert np.all(np.isfinite(ds[name].values)), name
    assert ds.sizes["validation_scenario"] == 8


def test_a_cell_of_the_results_equals_a_direct_computation(sweep_run, validation_stores):
    config, summary = sweep_run
    cell = {"M": 2, "m": 8, "n_q": 8, "learner": "rf_classifier", "seed": 0}
    direct = run_cell(validation_stores["train"], validation_stores["ideal"], validation_stores["nominal"], cell)
    ds = xr.open_zarr(summary["results"]).load().sel(M=2, m=8, n_q=8, learner="rf_classifier", seed=0)
    np.testing.assert_allclose(ds["J_learned"].values, direct["J_learned"])
    assert ds["recovered_advantage"].item() == pytest.approx(direct["metrics"]["recovered_advantage"])


def test_recorded_cells_are_not_recomputed(sweep_run):
    config, first = sweep_run
    extended = config.model_copy(update={"m": [4, 8, 12]})
    summary = sweep(extended)
    assert summary["reused"] == 8 and summary["computed"] == 4 and summary["solves"] == 0
    np.testing.assert_array_equal(xr.open_zarr(summary["results"])["m"].values, [4, 8, 12])


@pytest.mark.parametrize(
    "change, message",
    [
        ({"m": [25]}, r"M \+ m: must be <= N = 20"),
        ({"n_q": [99]}, r"n_q: must be <= 16"),
    ],
)
def test_bad_grids_are_rejected_before_any_cell(sweep_run, change, message):
    config, _ = sweep_run
    with pytest.raises(ValueError, match=message):
        sweep(config.model_copy(update=change))


def test_bad_learner_is_rejected_by_the_config(validation_stores):
    with pytest.raises(ValueError, match="learners"):
        SweepConfig(train_store="a", ideal_store="b", nominal_store="c", learners=["svm"])


def test_controller_export_names_and_largest_cells_first():
    from flows.sweep import SweepConfig, _largest_first, controller_directory

    base = dict(train_store="t", ideal_store="i", nominal_store="n", seeds=[3, 1])
    single = SweepConfig(**base, export_controllers="/x")
    assert (
        str(controller_directory(single, {"M": 10, "m": 50, "n_q": 9, "learner": "rf_classifier", "seed": 1}))
        == "/x/m50"
    )
    assert (
        controller_directory(single, {"M": 10, "m": 50, "n_q": 9, "learner": "rf_classifier", "seed": 3}) is None
    )  # only the first seed exports
    grid = SweepConfig(**base, M=[2, 4], export_controllers="/x")
    assert (
        str(controller_directory(grid, {"M": 4, "m": 8, "n_q": 9, "learner": "rf_classifier", "seed": 1}))
        == "/x/M4-m8-nq9-rf_classifier"
    )
    assert (
        controller_directory(SweepConfig(**base), {"M": 4, "m": 8, "n_q": 9, "learner": "rf_classifier", "seed": 1})
        is None
    )
    todo = [("a", {"m": 10, "n_q": 50}), ("b", {"m": 200, "n_q": 50}), ("c", {"m": 50, "n_q": 500})]
    assert [key for key, _ in _largest_first(todo)] == ["c", "b", "a"]
