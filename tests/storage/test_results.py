"""Sweep cell records assembled onto the grid (storage.results.assemble)."""

import numpy as np
import pytest

from storage.results import GRID_DIMS, PER_SCENARIO_VARIABLES, SCALAR_VARIABLES, assemble

SCENARIOS = [3, 1, 7]


def record(M, m, learner, seed=0, n_q=12, **metrics):
    """A cell whose every value tells its cell: recovered_advantage = 1000 M + 100 m + 10 seed."""
    value = 1000 * M + 100 * m + 10 * seed + (0.5 if learner == "mlp" else 0)
    return {
        "context": {"stores": "x"},
        "cell": {"M": M, "m": m, "n_q": n_q, "learner": learner, "seed": seed},
        "scenario": list(SCENARIOS),
        "metrics": {"recovered_advantage": value, "n_samples": 40, **metrics},
        **{name: [value + i + s for s in SCENARIOS] for i, name in enumerate(PER_SCENARIO_VARIABLES)},
    }


def test_records_in_any_order_land_on_their_cells_of_a_sorted_grid():
    records = [record(4, 6, "rf_classifier"), record(2, 3, "mlp", seed=1), record(2, 6, "rf_classifier")]
    ds = assemble(records)
    assert ds.sizes == {"M": 2, "m": 2, "n_q": 1, "learner": 2, "seed": 2, "validation_scenario": 3}
    assert ds["recovered_advantage"].dims == GRID_DIMS
    assert ds["J_learned"].dims == (*GRID_DIMS, "validation_scenario")
    assert list(ds["M"].values) == [2, 4] and list(ds["learner"].values) == ["mlp", "rf_classifier"]
    assert ds["M"].dtype == np.int64 and ds["learner"].dtype == object
    np.testing.assert_array_equal(ds["validation_scenario"].values, SCENARIOS)  # the records' order, not sorted
    assert set(ds.data_vars) == set(SCALAR_VARIABLES) | set(PER_SCENARIO_VARIABLES)
    cell = {"n_q": 12, "learner": "rf_classifier", "seed": 0}
    assert ds["recovered_advantage"].sel(M=4, m=6, **cell).item() == 4600
    assert ds["n_samples"].sel(M=4, m=6, **cell).item() == 40 and ds["n_samples"].dtype == float
    np.testing.assert_array_equal(
        ds["J_nominal"].sel(M=2, m=3, n_q=12, learner="mlp", seed=1).values, [2314.5, 2312.5, 2318.5]
    )
    # A cell with no record and a metric a record lacks: NaN.
    assert np.isnan(ds["recovered_advantage"].sel(M=4, m=3, **cell).item())
    assert np.isnan(ds["J_ideal"].sel(M=4, m=3, **cell).values).all()
    assert np.isnan(ds["gain_ideal"].values).all()
    assert int(np.isfinite(ds["recovered_advantage"].values).sum()) == 3


def test_the_datasets_attributes_say_how_it_was_scored():
    records = [{**record(2, 3, "mlp"), "score_estimates": {"by_scenario": "5-fold", "by_sample": "3-fold"}}]
    ds = assemble(records)
    assert ds.attrs == {"context": '{"stores": "x"}'}
    assert ds["test_accuracy"].attrs["long_name"].endswith(": 5-fold")
    assert ds["test_accuracy_by_sample"].attrs["long_name"].endswith(": 3-fold")
    assert assemble([record(2, 3, "mlp")])["test_accuracy"].attrs["long_name"].endswith(": 33 % split")


def test_inconsistent_records_are_refused():
    with pytest.raises(ValueError, match="nothing"):
        assemble([])
    other = {**record(2, 6, "mlp"), "scenario": [1, 3, 7]}
    with pytest.raises(ValueError, match="different validation scenarios"):
        assemble([record(2, 3, "mlp"), other])
    with pytest.raises(ValueError, match="more than once"):
        assemble([record(2, 3, "mlp"), record(2, 3, "mlp")])
