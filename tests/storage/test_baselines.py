"""Chunk Datasets of the baselines stage assembled into one Dataset (storage.baselines)."""

from types import SimpleNamespace

import numpy as np
import pytest
import xarray as xr

from closed_loop.baselines import BaselineRun
from closed_loop.controllers import ControllerResult
from storage.baselines import (
    assemble,
    chunk_dataset,
    chunk_key,
    chunk_recorded,
    open_chunk,
    save_chunk,
    save_chunk_dataset,
)

STEPS = 3


def ideal(scenarios) -> xr.Dataset:
    """The ideal store's selection a chunk runs on: its ids, J*, times and names."""
    return xr.Dataset(
        {"cost": ("scenario", [-float(s) for s in scenarios])},
        coords={
            "scenario": np.asarray(scenarios, dtype=np.int64),
            "time": [0.1 * k for k in range(STEPS + 1)],
            "state": ["p", "v"],
            "input": ["f"],
            "output": ["p"],
        },
    )


def result(name: str, offset: int, scenarios, held=None) -> ControllerResult:
    """Closed loops whose every value tells its scenario s, controller offset i, time k and column j."""
    s = np.asarray(scenarios, dtype=float)[:, None, None]
    k = np.arange(STEPS + 1, dtype=float)[None, :, None]

    def loop(columns: int, times: int) -> np.ndarray:
        return (100 * s + 10 * k + np.arange(columns)[None, None, :] + offset)[:, :times]

    return ControllerResult(
        name=name,
        knows=SimpleNamespace(label=lambda: f"knows {name}"),
        x=loop(2, STEPS + 1),
        u=loop(1, STEPS),
        y=loop(1, STEPS + 1),
        cost=np.asarray(scenarios, dtype=float) + offset,
        left_validity=np.zeros(len(scenarios), dtype=bool),
        step_seconds=np.asarray([[0.1 * step + sc for sc in scenarios] for step in range(STEPS)]),
        held_steps=held,
    )


def chunk(scenarios, names=("a", "b"), dropout_rate=None) -> xr.Dataset:
    run = BaselineRun(
        results={name: result(name, i, scenarios) for i, name in enumerate(names)},
        failed_solves={names[0]: np.full(len(scenarios), 2)},
        failed_estimates={},
    )
    under_dropout = None
    if dropout_rate is not None:  # only the last controller reads outputs
        held = np.asarray(scenarios, dtype=np.int64) % 3
        reader = names[-1]
        dropout_run = BaselineRun({reader: result(reader, 50, scenarios, held)}, {}, {})
        under_dropout = (dropout_rate, dropout_run)
    return chunk_dataset(run, ideal(scenarios), {"run": 1}, under_dropout)


def test_chunks_in_any_order_give_one_dataset_by_scenario():
    ds = assemble([chunk([5, 6]), chunk([1, 2, 3])])
    np.testing.assert_array_equal(ds["validation_scenario"].values, [1, 2, 3, 5, 6])
    np.testing.assert_array_equal(ds["cost"].sel(controller="b").values, [2, 3, 4, 6, 7])
    np.testing.assert_array_equal(ds["J_ideal"].values, [-1, -2, -3, -5, -6])
    # The closed loop times (step, scenario); the Dataset holds (controller, scenario, step).
    assert ds["step_seconds"].dims == ("controller", "validation_scenario", "step")
    np.testing.assert_allclose(ds["step_seconds"].sel(controller="a", validation_scenario=6).values, [6, 6.1, 6.2])
    assert ds["knows"].sel(controller="a").item() == "knows a"
    np.testing.assert_array_equal(ds["failed_solves"].values, [[2] * 5, [0] * 5])
    np.testing.assert_array_equal(ds["failed_estimates"].values, np.zeros((2, 5)))
    assert ds["failed_estimates"].dtype == np.int64 and ds["left_validity"].dtype == bool
    assert ds["controller"].dtype == object and ds["knows"].dtype == object
    assert ds.attrs == {"context": '{"run": 1}'} and "long_name" in ds["step_seconds"].attrs


def test_the_chunking_changes_no_value():
    whole = assemble([chunk([1, 2, 3, 5, 6], dropout_rate=0.2)])
    xr.testing.assert_identical(assemble([chunk([6], dropout_rate=0.2), chunk([3, 1, 5, 2], dropout_rate=0.2)]), whole)


def test_inconsistent_chunks_are_refused():
    with pytest.raises(ValueError, match="more than one chunk"):
        assemble([chunk([1, 2]), chunk([2, 3])])
    with pytest.raises(ValueError, match="different controllers"):
        assemble([chunk([1]), chunk([2], names=("a", "c"))])
    with pytest.raises(ValueError, match="different dropout rates"):
        assemble([chunk([1], dropout_rate=0.1), chunk([2])])
    shorter = chunk([2]).isel(time=slice(0, STEPS))
    with pytest.raises(ValueError, match="different plants, horizons"):
        assemble([chunk([1]), shorter])
    with pytest.raises(ValueError, match="nothing"):
        assemble([])


def test_a_chunk_is_recorded_whole_under_its_key(tmp_path):
    key = chunk_key({"run": 1}, [1, 2])
    assert key != chunk_key({"run": 1}, [1, 3]) and key != chunk_key({"run": 2}, [1, 2])
    assert not chunk_recorded(tmp_path, key)
    save_chunk_dataset(tmp_path, key, chunk([1, 2], dropout_rate=0.2))
    assert chunk_recorded(tmp_path, key)
    xr.testing.assert_identical(open_chunk(tmp_path, key), chunk([1, 2], dropout_rate=0.2))
    save_chunk_dataset(tmp_path, key, chunk([1, 2], dropout_rate=0.2))  # a second writer: the first one's stays
    assert [p.name for p in (tmp_path / "chunks").iterdir()] == [f"{key}.zarr"], "no temporary directory left"


def test_a_chunk_recorded_as_json_counts_as_not_recorded(tmp_path):
    key = chunk_key({"run": 1}, [1, 2])
    save_chunk(tmp_path, key, {"scenario": [1, 2], "cost": {"a": [1.0, 2.0]}})  # the older layout
    assert not chunk_recorded(tmp_path, key)


def test_the_closed_loops_are_assembled_by_scenario_with_the_stores_input_layout():
    ds = assemble([chunk([5, 6]), chunk([1, 2, 3])])
    assert ds["x"].dims == ("controller", "validation_scenario", "time", "state")
    np.testing.assert_array_equal(ds["x"].sel(controller="b", validation_scenario=6).values[2], [621, 622])
    u = ds["u"].sel(controller="a", validation_scenario=1).values[:, 0]
    np.testing.assert_array_equal(u[:3], [100, 110, 120])
    assert np.isnan(u[3]), "one input per step: NaN at the last time, as in a campaign store"
    assert list(ds["state"].values) == ["p", "v"] and ds["time"].values[-1] == pytest.approx(0.3)


def test_controllers_not_run_again_under_dropouts_get_nan_cost_and_no_held_step():
    ds = assemble([chunk([4, 2], dropout_rate=0.2), chunk([3], dropout_rate=0.2)])
    assert ds.attrs["dropout_rate"] == 0.2
    np.testing.assert_array_equal(ds["cost_under_dropout"].sel(controller="b").values, [52, 53, 54])
    assert np.isnan(ds["cost_under_dropout"].sel(controller="a").values).all()
    np.testing.assert_array_equal(ds["held_steps"].values, [[0, 0, 0], [2, 0, 1]])
    assert ds["held_steps"].dtype == np.int64
    assert "cost_under_dropout" not in assemble([chunk([1])]) and "dropout_rate" not in assemble([chunk([1])]).attrs
