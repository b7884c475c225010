"""tasks/aggregating.py on the small plant's campaigns: the round's cloud, its relabel
campaign and the union fit, each against what it says it is."""

import numpy as np
import pytest

from closed_loop.simulation import simulate_closed_loop
from optimal_control.relabel import applied_digest
from plants.model import get_model
from plants.sampling import draw_scenarios
from storage import schema
from storage.store import TrajectoryStore
from storage.training import derive_training_set
from tasks.aggregating import cloud_seed, fit_on_union, relabel_campaign, validation_costs
from tasks.evaluation import solved_ids

M, m = 2, 6


@pytest.fixture(scope="module")
def stores(validation_stores):
    return {name: TrajectoryStore(url).load() for name, url in validation_stores.items()}


@pytest.fixture(scope="module")
def fitted(stores):
    return fit_on_union(stores["train"], [], M=M, m=m, learner="rf_classifier", seed=0, validation_ds=stores["ideal"])


def test_cloud_seeds_are_distinct_62_bit_streams():
    seeds = {cloud_seed(base, round_index) for base in (0, 1, 7) for round_index in (0, 1, 2)}
    assert len(seeds) == 9 and all(0 <= seed < 2**62 for seed in seeds)
    assert cloud_seed(7, 1) == cloud_seed(7, 1)
    assert all(seed not in (0, 1, 7) for seed in seeds)


def test_the_union_of_the_campaign_alone_is_its_training_set(stores, fitted):
    controller, samples = fitted
    train = stores["train"]
    campaign = train.sel(scenario=solved_ids(train, None))
    assert samples == len(derive_training_set(campaign, M, m, bins=get_model("van_der_pol").input_bins)) > 0
    assert controller.M == M
    fewer = fit_on_union(train, [], M=M, m=m, learner="rf_classifier", seed=0, n_q=4)[1]
    assert fewer == 4 * m


def test_the_relabel_campaign_is_the_controller_on_its_own_cloud(stores, fitted):
    controller, _ = fitted
    train = stores["train"]
    spec, applied, costs = relabel_campaign(
        controller, train, round_index=1, cloud_size=3, switch_times=[2, 5], base_seed=1, description="round 1"
    )
    assert spec.seed == cloud_seed(1, 1) and spec.n_scenarios == 6
    assert spec.relabel.switch_times == [2, 5] and spec.relabel.applied_digest == applied_digest(applied)
    plant = get_model("van_der_pol")
    draws = draw_scenarios(plant, spec.seed, np.arange(3), nominal_w=False, w_sigma=spec.grid.w_sigma)
    again = simulate_closed_loop(
        plant, controller, draws.x0, draws.w, M=M, horizon=spec.horizon, dt=spec.dt, substeps=spec.substeps
    )
    np.testing.assert_array_equal(applied, again.u)
    np.testing.assert_array_equal(costs, again.cost)


def test_validation_costs_skip_the_unsolved_scenarios(stores, fitted):
    controller, _ = fitted
    ideal = stores["ideal"].copy(deep=True)
    ids, costs = validation_costs(controller, ideal)
    solved = ideal["scenario"].values[schema.solved_mask(ideal["status"].values)]
    np.testing.assert_array_equal(ids, solved)
    assert costs.shape == ids.shape and np.all(np.isfinite(costs))
    ideal["status"][0] = schema.FAILED
    fewer_ids, fewer_costs = validation_costs(controller, ideal)
    np.testing.assert_array_equal(fewer_ids, solved[solved != ideal["scenario"].values[0]])
    np.testing.assert_array_equal(fewer_costs, costs[ids != ideal["scenario"].values[0]])
