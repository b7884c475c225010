"""Derivation a block of scenarios at a time, and within a sample budget (issue 24): the
blocks concatenate to the whole store's training set, and a budget keeps whole scenarios
chosen by the stated rule."""

import numpy as np
import pytest
import xarray as xr

from learning.learners import scenarios_within_budget
from storage.training import derive_training_set, derive_training_set_within, training_set_blocks


def _same(a, b) -> None:
    for name in ("features", "targets", "scenario", "k"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert (a.M, a.m, a.feature_names, a.target_kind) == (b.M, b.m, b.feature_names, b.target_kind)


@pytest.mark.parametrize("block", [1, 3, 4, 100])
def test_blocks_concatenate_to_the_whole_training_set(solved_store, block):
    ds = solved_store.dataset()
    whole = derive_training_set(ds, 3, 5, past_inputs=True)
    blocks = list(training_set_blocks(ds, 3, 5, scenarios_per_block=block, past_inputs=True))
    assert all(len(part) for part in blocks)
    assert len(blocks) == -(-ds.sizes["scenario"] // block)
    for name in ("features", "targets", "scenario", "k"):
        np.testing.assert_array_equal(np.concatenate([getattr(part, name) for part in blocks]), getattr(whole, name))


def test_a_budget_that_holds_every_sample_changes_nothing(solved_store):
    ds = solved_store.dataset()
    whole = derive_training_set(ds, 2, 4)
    _same(derive_training_set_within(ds, 2, 4, max_samples=len(whole), scenarios_per_block=3), whole)


def test_a_budget_keeps_whole_scenarios_by_the_rule(solved_store):
    ds = solved_store.dataset()
    whole = derive_training_set(ds, 2, 4)  # 4 samples per scenario
    within = derive_training_set_within(ds, 2, 4, max_samples=4 * 3 + 2, seed=7, scenarios_per_block=3)
    kept = np.unique(within.scenario)
    assert len(kept) == 3 and len(within) == 12  # whole scenarios only, as many as fit
    expected = scenarios_within_budget(np.unique(whole.scenario), np.full(10, 4), 14, seed=7)
    np.testing.assert_array_equal(kept, expected)
    _same(within, derive_training_set(ds, 2, 4, scenarios=kept))


def test_the_rule_is_a_pure_function_of_seed_and_scenario_id():
    ids = np.arange(1000)
    kept = scenarios_within_budget(ids, np.full(ids.shape, 5), 5 * 100, seed=3)
    assert len(kept) == 100 and np.all(np.diff(kept) > 0)
    # the lowest priorities of the seed's stream, whatever the order the ids come in
    priority = np.random.default_rng(np.random.SeedSequence([3, 24])).random(1000)
    np.testing.assert_array_equal(kept, np.sort(np.argsort(priority)[:100]))
    shuffled = np.random.default_rng(0).permutation(ids)
    np.testing.assert_array_equal(np.sort(scenarios_within_budget(shuffled, 5, 500, seed=3)), kept)
    other = scenarios_within_budget(ids, 5, 5 * 100, seed=4)
    assert len(np.intersect1d(kept, other)) < 40  # another seed, another sample


def test_the_rule_takes_uneven_scenarios_while_they_fit():
    kept = scenarios_within_budget(np.array([0, 1, 2]), np.array([5, 1, 9]), 6, seed=0)
    assert sum(np.array([5, 1, 9])[kept]) <= 6


@pytest.mark.parametrize(
    "max_samples, message", [(0, "max_samples: must be an integer >= 1"), (2.5, "max_samples"), (True, "max_samples")]
)
def test_bad_budgets_are_refused_naming_the_field(max_samples, message):
    with pytest.raises(ValueError, match=message):
        scenarios_within_budget(np.arange(3), 1, max_samples, seed=0)


def test_bad_block_sizes_are_refused_naming_the_field(solved_store):
    with pytest.raises(ValueError, match="scenarios_per_block: must be an integer >= 1, got 0"):
        next(training_set_blocks(solved_store.dataset(), 2, 4, scenarios_per_block=0))


def test_each_block_holds_its_own_scenarios(solved_store):
    ds = xr.open_zarr(solved_store.url)
    assert ds["y"].chunks is not None  # lazily opened: a block reads its own chunks only
    sizes = [len(np.unique(part.scenario)) for part in training_set_blocks(ds, 2, 4, scenarios_per_block=4)]
    assert sizes == [4, 4, 2]
