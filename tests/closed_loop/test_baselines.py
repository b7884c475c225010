"""Every controller on one batch (closed_loop.baselines): known answers, and chunking that
changes no cost."""

import numpy as np
import pytest

from closed_loop.baselines import IDEAL_REPLAY, REPLAY, LearnedFeedback, NmpcSettings, nmpc_machinery, run_baselines
from closed_loop.controllers import solve_open_loop
from closed_loop.windows import append_clock
from plants.sampling import draw_scenarios

HORIZON = 16
SETTINGS = NmpcSettings(every=4, compile=False)


def position_feedback(windows):
    """A fixed rule standing in for a fitted window feedback: push against the position."""
    return np.clip(-2.0 * windows[:, :1], -1.0, 1.0)


def clocked_feedback(features):
    return np.clip(-2.0 * features[:, :1] * (features[:, -1:] < 8), -1.0, 1.0)


@pytest.fixture(scope="module")
def case(van_der_pol):
    draws = draw_scenarios(van_der_pol, 11, range(5))
    ideal, j_star = solve_open_loop(van_der_pol, draws.x0, draws.w, horizon=HORIZON, compile=False)
    nominal_w = np.tile(van_der_pol.w_nominal, (5, 1))
    nominal, _ = solve_open_loop(van_der_pol, draws.x0, nominal_w, horizon=HORIZON, compile=False)
    machinery = nmpc_machinery(van_der_pol, HORIZON, SETTINGS)
    feedbacks = [
        LearnedFeedback("rule", position_feedback, 2),
        LearnedFeedback("rule + clock", clocked_feedback, 2, clock=True),
    ]
    return draws, ideal, nominal, j_star, machinery, feedbacks


def run(van_der_pol, case, rows):
    draws, ideal, nominal, _, machinery, feedbacks = case
    return run_baselines(
        van_der_pol,
        draws.x0[rows],
        draws.w[rows],
        ideal[rows],
        nominal[rows],
        feedbacks,
        SETTINGS,
        horizon=HORIZON,
        machinery=machinery,
    )


def test_every_controller_runs_and_the_ideal_replay_reproduces_j_star(van_der_pol, case):
    j_star = case[3]
    whole = run(van_der_pol, case, slice(None))
    state, output = SETTINGS.nmpc_names()
    assert list(whole.results) == [IDEAL_REPLAY, REPLAY, state, output, "rule", "rule + clock"]
    np.testing.assert_allclose(whole.results[IDEAL_REPLAY].cost, j_star, rtol=1e-12)
    for name, result in whole.results.items():
        assert np.all(result.cost >= j_star - 1e-6 * np.abs(j_star)), name
        assert result.step_seconds.shape == (HORIZON, 5)
    assert whole.knows()[REPLAY] == "outputs + x0" and whole.knows()[output] == "outputs only"
    assert set(whole.failed_solves) == {state, output} and whole.failed_solves[state].shape == (5,)
    # The clocked rule is the plain one until k = 8, then coasts.
    plain, clocked = whole.results["rule"].u, whole.results["rule + clock"].u
    np.testing.assert_array_equal(plain[:, :8], clocked[:, :8])
    assert np.all(clocked[:, 8:] == 0.0) and not np.all(plain[:, 8:] == 0.0)


def test_chunks_give_the_costs_of_one_batch(van_der_pol, case):
    whole = run(van_der_pol, case, slice(None))
    for chunks in ([slice(0, 2), slice(2, 5)], [slice(0, 1), slice(1, 4), slice(4, 5)]):
        parts = [run(van_der_pol, case, rows) for rows in chunks]
        for name, result in whole.results.items():
            for variable in ("x", "u", "y", "cost", "left_validity"):
                np.testing.assert_array_equal(
                    np.concatenate([getattr(p.results[name], variable) for p in parts]),
                    getattr(result, variable),
                    err_msg=f"{name} {variable}",
                )
        for name, failed in whole.failed_solves.items():
            np.testing.assert_array_equal(np.concatenate([p.failed_solves[name] for p in parts]), failed)


def test_settings_refuse_bad_values():
    with pytest.raises(ValueError, match="every"):
        NmpcSettings(every=0)
    with pytest.raises(ValueError, match="sigma_y"):
        NmpcSettings(sigma_y=0.0)
    with pytest.raises(ValueError, match="mode"):
        NmpcSettings(mode="other")


def test_machinery_of_another_horizon_is_refused(van_der_pol, case):
    draws, ideal, nominal, _, machinery, _ = case
    with pytest.raises(ValueError, match="horizon"):
        run_baselines(
            van_der_pol, draws.x0, draws.w, ideal[:, :8], nominal[:, :8], [], SETTINGS, horizon=8, machinery=machinery
        )


def test_the_clock_column_is_k_for_a_step_or_for_each_sample():
    features = np.arange(6.0).reshape(3, 2)
    np.testing.assert_array_equal(append_clock(features, 7)[:, -1], [7, 7, 7])
    np.testing.assert_array_equal(append_clock(features, np.array([3, 4, 5]))[:, 2], [3, 4, 5])
    np.testing.assert_array_equal(append_clock(features, 7)[:, :2], features)
