"""Chunk records of the baselines stage assembled into one Dataset (storage.baselines)."""

import numpy as np
import pytest

from storage.baselines import assemble, chunk_key, load_chunk, save_chunk


def record(scenarios, names=("a", "b"), steps=3):
    n = len(scenarios)
    values = {name: [float(s) + i for s in scenarios] for i, name in enumerate(names)}
    return {
        "context": {"run": 1},
        "scenario": list(scenarios),
        "J_ideal": [-float(s) for s in scenarios],
        "controllers": list(names),
        "knows": {name: f"knows {name}" for name in names},
        "cost": values,
        "left_validity": {name: [False] * n for name in names},
        "failed_solves": {name: [0] * n for name in names},
        "failed_estimates": {name: [1] * n for name in names},
        "step_seconds": {name: [[0.1 * k + s for s in scenarios] for k in range(steps)] for name in names},
    }


def test_chunks_in_any_order_give_one_dataset_by_scenario():
    ds = assemble([record([5, 6]), record([1, 2, 3])])
    np.testing.assert_array_equal(ds["validation_scenario"].values, [1, 2, 3, 5, 6])
    np.testing.assert_array_equal(ds["cost"].sel(controller="b").values, [2, 3, 4, 6, 7])
    np.testing.assert_array_equal(ds["J_ideal"].values, [-1, -2, -3, -5, -6])
    # Records hold (step, scenario); the Dataset (controller, scenario, step).
    np.testing.assert_allclose(ds["step_seconds"].sel(controller="a", validation_scenario=6).values, [6, 6.1, 6.2])
    assert ds["knows"].sel(controller="a").item() == "knows a"
    assert ds["failed_estimates"].dtype.kind == "i" and ds["left_validity"].dtype == bool


def test_inconsistent_chunks_are_refused():
    with pytest.raises(ValueError, match="more than one chunk"):
        assemble([record([1, 2]), record([2, 3])])
    with pytest.raises(ValueError, match="different controllers"):
        assemble([record([1]), record([2], names=("a", "c"))])
    with pytest.raises(ValueError, match="nothing"):
        assemble([])


def test_a_chunk_record_round_trips_under_its_key(tmp_path):
    key = chunk_key({"run": 1}, [1, 2])
    assert key != chunk_key({"run": 1}, [1, 3]) and key != chunk_key({"run": 2}, [1, 2])
    assert load_chunk(tmp_path, key) is None
    save_chunk(tmp_path, key, record([1, 2]))
    assert load_chunk(tmp_path, key) == record([1, 2])


def with_trajectories(rec, steps=3):
    rec = dict(rec)
    rec["time"] = [0.1 * k for k in range(steps + 1)]
    rec["names"] = {"state": ["p", "v"], "input": ["f"], "output": ["p"]}
    for variable, n, length in (("x", 2, steps + 1), ("u", 1, steps), ("y", 1, steps + 1)):
        rec[variable] = {
            name: [[[100 * s + 10 * k + j + i for j in range(n)] for k in range(length)] for s in rec["scenario"]]
            for i, name in enumerate(rec["controllers"])
        }
    return rec


def test_the_closed_loops_are_assembled_by_scenario_with_the_stores_input_layout():
    ds = assemble([with_trajectories(record([5, 6])), with_trajectories(record([1, 2, 3]))])
    assert ds["x"].dims == ("controller", "validation_scenario", "time", "state")
    np.testing.assert_array_equal(ds["x"].sel(controller="b", validation_scenario=6).values[2], [621, 622])
    u = ds["u"].sel(controller="a", validation_scenario=1).values[:, 0]
    np.testing.assert_array_equal(u[:3], [100, 110, 120])
    assert np.isnan(u[3]), "one input per step: NaN at the last time, as in a campaign store"
    assert list(ds["state"].values) == ["p", "v"] and ds["time"].values[-1] == pytest.approx(0.3)


def test_records_without_closed_loops_assemble_without_them_and_count_as_not_recorded():
    from storage.baselines import has_trajectories

    ds = assemble([with_trajectories(record([1])), record([2])])
    assert "x" not in ds and "cost" in ds
    assert not has_trajectories(record([2])) and has_trajectories(with_trajectories(record([2])))
    assert not has_trajectories(None)
