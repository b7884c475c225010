"""Property-based checks of the sampler: a scenario is a pure function of (seed, id)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from plants.sampling import draw_scenario, draw_scenarios
from tests.strategies import scenario_ids as ids
from tests.strategies import seeds


@settings(max_examples=30, deadline=None)
@given(seed=seeds, scenario_id=ids)
def test_a_scenario_is_pure_in_seed_and_id_with_positive_w(reactor, seed, scenario_id):
    x0, w, redraws = draw_scenario(reactor, seed, scenario_id)
    again = draw_scenario(reactor, seed, scenario_id)
    np.testing.assert_array_equal(x0, again[0])
    np.testing.assert_array_equal(w, again[1])
    assert redraws == again[2] >= 0
    assert np.all(w > 0)
    assert np.all(x0 >= np.asarray(reactor.x0_lower)) and np.all(x0 <= np.asarray(reactor.x0_upper))


@settings(max_examples=15, deadline=None)
@given(seed=seeds, chosen=st.lists(ids, min_size=1, max_size=8, unique=True))
def test_a_scenario_does_not_depend_on_which_others_are_drawn(reactor, seed, chosen):
    """Drawing ids in any order, in any batch, gives each one the draw it has alone."""
    draws = draw_scenarios(reactor, seed, chosen[::-1])
    for row, scenario_id in enumerate(chosen[::-1]):
        x0, w, _ = draw_scenario(reactor, seed, scenario_id)
        np.testing.assert_array_equal(draws.x0[row], x0)
        np.testing.assert_array_equal(draws.w[row], w)
