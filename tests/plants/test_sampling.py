import numpy as np
import pytest

from plants.sampling import draw_scenario, draw_scenarios


def test_draws_do_not_depend_on_chunking_or_order(reactor):
    whole = draw_scenarios(reactor, 11, range(40))
    for chunk in (1, 7, 16, 40):
        parts = [draw_scenarios(reactor, 11, range(a, min(a + chunk, 40))) for a in range(0, 40, chunk)]
        np.testing.assert_array_equal(np.concatenate([p.x0 for p in parts]), whole.x0)
        np.testing.assert_array_equal(np.concatenate([p.w for p in parts]), whole.w)
    backwards = draw_scenarios(reactor, 11, range(39, -1, -1))
    np.testing.assert_array_equal(backwards.w[::-1], whole.w)


def test_seed_changes_the_draws(reactor):
    assert not np.allclose(draw_scenarios(reactor, 1, range(5)).w, draw_scenarios(reactor, 2, range(5)).w)


def test_x0_in_box_and_w_follows_the_paper_law(reactor):
    draws = draw_scenarios(reactor, 3, range(4000))
    assert np.all(draws.x0 >= reactor.x0_lower) and np.all(draws.x0 <= reactor.x0_upper)
    nu = draws.w / np.asarray(reactor.w_nominal) - 1.0
    assert np.all(draws.w > 0)
    np.testing.assert_allclose(nu.mean(axis=0), 0.0, atol=0.03)
    np.testing.assert_allclose(nu.std(axis=0), 0.33, atol=0.02)


def test_unphysical_draws_are_redrawn_and_recorded(reactor):
    draws = draw_scenarios(reactor, 3, range(300), w_sigma=(1.0, 1.0, 1.0))
    assert np.all(draws.w > 0)
    assert draws.w_redraws.max() > 0  # with sigma 1, 1 + nu < 0 for 16 % of draws
    x0, w, redraws = draw_scenario(reactor, 3, int(np.argmax(draws.w_redraws)), w_sigma=(1.0, 1.0, 1.0))
    assert redraws == draws.w_redraws.max()


def test_nominal_campaign_keeps_x0_and_fixes_w(reactor):
    sampled = draw_scenarios(reactor, 9, range(10))
    nominal = draw_scenarios(reactor, 9, range(10), nominal_w=True)
    np.testing.assert_array_equal(nominal.x0, sampled.x0)
    np.testing.assert_array_equal(nominal.w, np.tile(reactor.w_nominal, (10, 1)))


def test_negative_scenario_id_is_rejected(reactor):
    with pytest.raises(ValueError, match="scenario_id: must be >= 0"):
        draw_scenario(reactor, 0, -1)
