import numpy as np
import pytest

from closed_loop.feedback import Warmup
from closed_loop.simulation import simulate_closed_loop, simulate_closed_loops
from closed_loop.windows import output_windows
from plants.discretization import BatchPlant
from plants.sampling import draw_scenarios


def test_constant_feedback_reproduces_the_open_loop(reactor):
    draws = draw_scenarios(reactor, 0, range(6))
    result = simulate_closed_loop(reactor, lambda windows: np.full((windows.shape[0], 1), 0.3), draws.x0, draws.w, M=10)
    u = np.full((6, reactor.horizon, 1), 0.3)
    x, y, cost = BatchPlant(reactor).simulate(draws.x0, u, draws.w)
    np.testing.assert_allclose(result.x, x)
    np.testing.assert_allclose(result.cost, cost)
    assert not result.left_validity.any()


def test_feedback_sees_the_training_windows_and_is_clipped(reactor):
    seen = []
    M = 4

    def feedback(windows):
        seen.append(windows.copy())
        return 10 * windows[:, :1] - 1.0  # far outside U on both sides

    draws = draw_scenarios(reactor, 1, range(3))
    result = simulate_closed_loop(reactor, feedback, draws.x0, draws.w, M=M, horizon=30)
    assert np.all(result.u >= 0.049) and np.all(result.u <= 0.449)
    # From k = M on, the feedback received exactly the windows of the training set.
    expected = output_windows(result.y[:, :30], M)
    np.testing.assert_array_equal(np.stack(seen[M:], axis=1), expected)
    # Before that, the window is padded with y_0.
    first = seen[0]
    np.testing.assert_array_equal(first, np.repeat(result.y[:, 0], M + 1, axis=1))


@pytest.mark.parametrize(
    "warmup", [Warmup("constant", value=(0.449,)), Warmup("sequence", sequence=np.full((5, 1), 0.449))]
)
def test_warmup_policies_apply_inputs_before_the_first_full_window(reactor, warmup):
    calls = []

    def feedback(windows):
        calls.append(1)
        return np.full((windows.shape[0], 1), 0.049)

    draws = draw_scenarios(reactor, 2, range(2))
    result = simulate_closed_loop(reactor, feedback, draws.x0, draws.w, M=5, horizon=12, warmup=warmup)
    np.testing.assert_array_equal(result.u[:, :5, 0], 0.449)
    np.testing.assert_array_equal(result.u[:, 5:, 0], 0.049)
    assert len(calls) == 12 - 5


def test_unknown_warmup_policy_is_rejected(reactor):
    draws = draw_scenarios(reactor, 2, range(1))
    with pytest.raises(ValueError, match="warmup.policy: must be one of"):
        simulate_closed_loop(reactor, lambda w: w[:, :1], draws.x0, draws.w, M=2, horizon=3, warmup=Warmup("magic"))


def test_feedbacks_simulated_together_equal_each_one_alone(reactor):
    draws = draw_scenarios(reactor, 3, range(4))

    def bang(level):
        return lambda windows: np.where(windows[:, :1] > level, 0.049, 0.449)

    sequence = np.full((4, 3, 1), 0.2)
    for warmup in (Warmup(), Warmup("sequence", sequence=sequence)):
        together = simulate_closed_loops(
            reactor, [bang(0.05), bang(0.1)], draws.x0, draws.w, M=3, horizon=25, warmup=warmup
        )
        for level, result in zip((0.05, 0.1), together, strict=True):
            alone = simulate_closed_loop(reactor, bang(level), draws.x0, draws.w, M=3, horizon=25, warmup=warmup)
            for name in ("x", "u", "y", "cost", "left_validity"):
                np.testing.assert_array_equal(getattr(result, name), getattr(alone, name))
    assert not np.array_equal(together[0].u, together[1].u)  # two different closed loops
