"""The nominal open-loop replay and the baselines table of the reproduce report (issue 8)."""

import numpy as np
import pytest
import xarray as xr

from closed_loop.metrics import compare_controllers
from plants.discretization import BatchPlant
from plants.model import get_model
from storage.store import TrajectoryStore
from tasks.evaluation import nominal_replay_costs
from tasks.report import REPLAY, baselines_markdown


@pytest.fixture(scope="module")
def stores(validation_stores):
    return {name: TrajectoryStore(url).dataset().load() for name, url in validation_stores.items()}


def test_replaying_the_ideal_inputs_gives_j_star(stores):
    ideal = stores["ideal"]
    np.testing.assert_allclose(nominal_replay_costs(ideal, ideal), ideal["cost"].values, rtol=1e-12)


def test_the_replay_is_the_nominal_optimum_on_the_true_plant(stores):
    ideal, nominal = stores["ideal"], stores["nominal"]
    costs = nominal_replay_costs(ideal, nominal)
    horizon = ideal.sizes["time"] - 1
    _, _, expected = BatchPlant(get_model("van_der_pol")).simulate(
        ideal["x0"].values, nominal["u"].values[:, :horizon], ideal["w"].values
    )
    np.testing.assert_allclose(costs, expected, rtol=1e-12)
    assert np.all(costs >= ideal["cost"].values - 1e-9 * np.abs(ideal["cost"].values))


def test_the_replay_refuses_stores_of_other_scenarios(stores):
    other = stores["train"].isel(scenario=slice(0, stores["ideal"].sizes["scenario"]))
    with pytest.raises(ValueError, match="not the ideal validation campaign's"):
        nominal_replay_costs(stores["ideal"], other)


def test_the_baselines_table_reads_the_sweep_costs():
    rng = np.random.default_rng(1)
    j_star = -40 + rng.normal(0, 1, 12)
    learned = j_star[None, :, None] + rng.uniform(1, 3, (2, 12, 3))  # (m, scenario, seed)
    nominal = j_star[None, :, None] + rng.uniform(5, 9, (2, 12, 3))
    dims = ("M", "m", "n_q", "learner", "seed", "validation_scenario")

    def cells(values):
        return (dims, values.transpose(0, 2, 1)[None, :, None, None])

    results = xr.Dataset(
        {
            "J_ideal": cells(np.broadcast_to(j_star[None, :, None], (2, 12, 3)).copy()),
            "J_learned": cells(learned),
            "J_nominal": cells(nominal),
        },
        coords={
            "M": [4],
            "m": [10, 20],
            "n_q": [30],
            "learner": ["rf"],
            "seed": [0, 1, 2],
            "validation_scenario": np.arange(12),
        },
    )
    replay = j_star + 2.0
    replay[3] = np.nan  # a failed nominal solve
    table = baselines_markdown(results, replay)
    keep = np.arange(12) != 3
    expected = compare_controllers(
        {REPLAY: replay[keep], "learned, m = 20": learned[1].mean(axis=1)[keep]}, j_star[keep], baselines=[REPLAY]
    )["learned, m = 20"]
    row = next(line for line in table.splitlines() if line.startswith("| learned, m = 20 |"))
    assert f"{expected.gap.mean:.2%} [{expected.gap.ci[0]:.2%}, {expected.gap.ci[1]:.2%}]" in row
    assert f"{expected.advantages[REPLAY].ratio_of_means:.1%}" in row
    assert "| paper's nominal, m = 10 | outputs only |" in table and "| nominal replay | outputs + x0 |" in table
    assert "1 scenario(s) without a replay cost are left out." in table
