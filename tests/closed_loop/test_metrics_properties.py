"""Property-based checks of the metrics: invariances and the zero-gain cases."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from closed_loop.metrics import closed_loop_metrics, gap_to_ideal, recovered_advantage
from tests.strategies import cost_sets


@settings(max_examples=40, deadline=None)
@given(costs=cost_sets(), scale=st.floats(min_value=0.1, max_value=10.0), shift=st.floats(-5.0, 5.0))
def test_the_ratio_of_means_is_invariant_to_a_common_scale_and_shift(costs, scale, shift):
    j_star, j_base, j = costs
    plain = recovered_advantage(j, j_base, j_star)
    moved = recovered_advantage(scale * j + shift, scale * j_base + shift, scale * j_star + shift, tolerance=0.0)
    if np.isfinite(plain.ratio_of_means) and abs(j_base.mean() - j_star.mean()) > 1e-6 * np.abs(j_star).mean():
        np.testing.assert_allclose(moved.ratio_of_means, plain.ratio_of_means, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(moved.difference, scale * plain.difference, rtol=1e-7, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(costs=cost_sets(), data=st.data())
def test_the_point_values_do_not_depend_on_the_scenario_order(costs, data):
    j_star, j_base, j = costs
    order = np.array(data.draw(st.permutations(range(j_star.size))))
    a = closed_loop_metrics(j_star, j_base, j, n_bootstrap=20)
    b = closed_loop_metrics(j_star[order], j_base[order], j[order], n_bootstrap=20)
    for name in ("gain_ideal", "gain_learned", "recovered_advantage", "recovered_ratio_of_means"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=1e-9, atol=1e-12, equal_nan=True)
    assert a.learned_beats_ideal == b.learned_beats_ideal and a.nominal_beats_ideal == b.nominal_beats_ideal
    np.testing.assert_allclose(b.recovered_median_per_scenario, a.recovered_median_per_scenario, equal_nan=True)


@settings(max_examples=30, deadline=None)
@given(costs=cost_sets())
def test_the_zero_gain_cases(costs):
    j_star, j_base, j = costs
    # The ideal itself: no gap, every scenario a tie, all of the advantage recovered.
    gap = gap_to_ideal(j_star, j_star)
    assert gap.mean == 0 and gap.ties == j_star.size and gap.beats_ideal == 0
    # A baseline that ties with J* everywhere: nothing to recover, so no ratio, never a number.
    tied = recovered_advantage(j, j_star.copy(), j_star)
    assert np.isnan(tied.ratio_of_means) and np.isnan(tied.median_per_scenario)
    assert tied.zero_ideal_gain == j_star.size
    # The controller is the baseline: nothing gained where the baseline had anything to gain.
    same = recovered_advantage(j_base, j_base, j_star)
    if np.isfinite(same.ratio_of_means):
        assert same.ratio_of_means == 0 and same.difference == 0
        assert same.median_per_scenario == 0
