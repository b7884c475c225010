import numpy as np
import pytest

from closed_loop.controllers import (
    CertaintyEquivalenceNmpc,
    Controller,
    HorizonSolvers,
    Knowledge,
    OpenLoopReplay,
    ShrinkingHorizonNmpc,
    WindowFeedback,
    simulate_controllers,
    solve_open_loop,
)
from closed_loop.estimation import FullInformationEstimator
from closed_loop.feedback import Warmup
from closed_loop.windows import latest_window
from plants.discretization import batch_plant
from plants.sampling import draw_scenarios

HORIZON = 30


def bang(level):
    return lambda windows: np.where(windows[:, :1] > level, 0.049, 0.449)


def paper_closed_loop(model, law, x0, w, M, horizon, sequence=None):
    """The paper's closed loop written out for one scenario at a time: measure y_k, form the
    window of the last M + 1 outputs (y_0 repeated before k = M), apply the law (or the
    warm-up sequence before k = M), clip to U, step the plant, add the stage cost."""
    plant = batch_plant(model, model.dt, model.substeps)
    lower, upper = np.asarray(model.input_lower), np.asarray(model.input_upper)
    x, u, cost = [], [], []
    for x0_j, w_j in zip(x0, w, strict=True):
        state, outputs, inputs, total = x0_j[None], [], [], 0.0
        previous = 0.5 * (lower + upper)[None]
        for k in range(horizon):
            outputs.append(plant.measure(state, previous, w_j[None])[0])
            if sequence is not None and k < M:
                u_k = sequence[k][None]
            else:
                history = [outputs[0]] * max(M - k, 0) + outputs[max(k - M, 0) : k + 1]
                u_k = np.asarray(law(latest_window(np.array(history)[None], M)), dtype=float).reshape(1, -1)
            u_k = np.clip(u_k, lower, upper)
            state = plant.step(state, u_k, w_j[None])
            total += float(plant.stage_cost(state, u_k, w_j[None])[0])
            inputs.append(u_k[0])
            previous = u_k
        x.append(state[0])
        u.append(inputs)
        cost.append(total)
    return np.array(x), np.array(u), np.array(cost)


@pytest.mark.parametrize("warmup", ["pad", "sequence"])
def test_window_feedback_is_the_paper_closed_loop(reactor, warmup):
    draws = draw_scenarios(reactor, 3, range(4))
    sequence = np.full((3, 1), 0.2)
    policy = Warmup() if warmup == "pad" else Warmup("sequence", sequence=sequence)
    controllers = [WindowFeedback(f"bang {level}", bang(level), 3, warmup=policy) for level in (0.05, 0.1)]
    got = simulate_controllers(reactor, controllers, draws.x0, draws.w, horizon=25)
    for level, controller in zip((0.05, 0.1), controllers, strict=True):
        x_end, u, cost = paper_closed_loop(
            reactor, bang(level), draws.x0, draws.w, 3, 25, sequence if warmup == "sequence" else None
        )
        mine = got[controller.name]
        np.testing.assert_allclose(mine.u, u, rtol=0, atol=1e-12)
        np.testing.assert_allclose(mine.x[:, -1], x_end, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(mine.cost, cost, rtol=1e-10)
        assert mine.step_seconds.shape == (25, 4) and np.all(mine.step_seconds >= 0)
    assert not np.array_equal(got["bang 0.05"].u, got["bang 0.1"].u)  # two different closed loops


class Spy(Controller):
    def __init__(self, name, knows):
        self.name, self.knows, self.seen = name, knows, []

    def act(self, observation):
        self.seen.append(observation)
        return np.full((observation.y.shape[0], 1), 0.3)


def test_a_controller_sees_only_what_it_knows(reactor):
    draws = draw_scenarios(reactor, 4, range(3))
    blind, full = Spy("outputs", Knowledge()), Spy("everything", Knowledge(x0=True, state=True, w=True))
    results = simulate_controllers(reactor, [blind, full], draws.x0, draws.w, horizon=6)
    for seen in blind.seen:
        assert seen.x is None and seen.x0 is None and seen.w is None
        assert seen.y.shape == (3, seen.k + 1, 1) and seen.u.shape == (3, seen.k, 1)
    np.testing.assert_array_equal(full.seen[4].x, results["everything"].x[:, 4])
    np.testing.assert_array_equal(full.seen[0].w, draws.w)
    assert Knowledge().label() == "outputs only" and Knowledge(x0=True).label() == "outputs + x0"


@pytest.fixture(scope="module")
def nominal_case(reactor):
    """Scenarios whose true w is w0: the nominal optimum is the ideal one."""
    draws = draw_scenarios(reactor, 5, range(3), nominal_w=True)
    inputs, j_star = solve_open_loop(reactor, draws.x0, draws.w, horizon=HORIZON, compile=False)
    return draws, inputs, j_star


@pytest.mark.parametrize("mode", ["per_horizon", "weighted"])
def test_with_w0_the_replay_and_the_nmpc_equal_the_ideal(reactor, nominal_case, mode):
    draws, inputs, j_star = nominal_case
    solvers = HorizonSolvers(reactor, HORIZON, mode=mode, compile=False)
    nmpc = ShrinkingHorizonNmpc(solvers, every=10)
    replay = OpenLoopReplay("nominal replay", inputs)
    results = simulate_controllers(reactor, [replay, nmpc], draws.x0, draws.w, horizon=HORIZON)
    np.testing.assert_allclose(results["nominal replay"].cost, j_star, rtol=1e-12)
    # Bellman: re-solving from a state on the optimal trajectory continues it.
    np.testing.assert_allclose(results[nmpc.name].cost, j_star, rtol=1e-6)
    assert nmpc.failed_solves == 0
    # Steps that re-solve cost more than steps that read the plan.
    times = results[nmpc.name].step_seconds
    assert times[::10].mean() > times[1::10].mean()


def test_certainty_equivalence_nmpc_learns_w_from_the_outputs(reactor):
    draws = draw_scenarios(reactor, 7, range(2))
    estimator = FullInformationEstimator(reactor, HORIZON, sigma_y=1e-4, compile=False)
    ce = CertaintyEquivalenceNmpc(HorizonSolvers(reactor, HORIZON, compile=False), estimator, every=10)
    _, j_star = solve_open_loop(reactor, draws.x0, draws.w, horizon=HORIZON, compile=False)
    results = simulate_controllers(reactor, [ce], draws.x0, draws.w, horizon=HORIZON)
    assert ce.failed_solves == 0 and ce.failed_estimates == 0
    assert np.all(results[ce.name].knows == Knowledge())
    gap = (results[ce.name].cost - j_star) / np.abs(j_star)
    # Measured 1e-8 on these two (a 30-step optimum sits mostly on the input bounds, so a
    # rough w suffices); a regression bound, not a theorem.
    assert np.all(gap > -1e-6) and np.all(gap < 1e-4), gap
    assert np.all(np.isfinite(ce.estimates_w)) and not np.allclose(ce.estimates_w, reactor.w_nominal)


def test_bad_controllers_are_rejected(reactor):
    draws = draw_scenarios(reactor, 8, range(2))
    with pytest.raises(ValueError, match="inputs must have shape"):
        simulate_controllers(reactor, [OpenLoopReplay("r", np.zeros((2, 5, 1)))], draws.x0, draws.w, horizon=6)
    with pytest.raises(ValueError, match="distinct names"):
        simulate_controllers(reactor, [Spy("a", Knowledge()), Spy("a", Knowledge())], draws.x0, draws.w, horizon=2)
    with pytest.raises(ValueError, match="every \\(K\\)"):
        ShrinkingHorizonNmpc(HorizonSolvers(reactor, 6, compile=False), every=0)
    with pytest.raises(ValueError, match="mode: must be one of"):
        HorizonSolvers(reactor, 6, mode="magic")


def test_the_stage_weighted_nlp_solves_each_shorter_horizon_like_its_own_nlp(reactor):
    from optimal_control.ocp import OcpSolver

    draws = draw_scenarios(reactor, 9, range(2), nominal_w=True)
    weighted = OcpSolver(reactor, horizon=20, stage_weighted=True, compile=False)
    for remaining in (20, 12, 3):
        own = OcpSolver(reactor, horizon=remaining, compile=False)
        for x0, w in zip(draws.x0, draws.w, strict=True):
            a, b = weighted.solve(x0, w, remaining=remaining), own.solve(x0, w)
            assert a.succeeded and a.u.shape == (remaining, 1) and a.x.shape == (remaining + 1, 3)
            assert a.cost == pytest.approx(b.cost, rel=1e-7)
    with pytest.raises(ValueError, match="remaining: must be in \\[1, 20\\]"):
        weighted.solve(draws.x0[0], draws.w[0], remaining=21)
    with pytest.raises(ValueError, match="stage_weighted=True"):
        OcpSolver(reactor, horizon=5, compile=False).solve(draws.x0[0], draws.w[0], remaining=3)


def test_a_warm_start_is_one_more_start_of_the_same_problem(reactor):
    from optimal_control.ocp import OcpSolver

    draws = draw_scenarios(reactor, 10, range(1), nominal_w=True)
    solver = OcpSolver(reactor, horizon=15, compile=False)
    cold = solver.solve(draws.x0[0], draws.w[0])
    warm = solver.solve(draws.x0[0], draws.w[0], initial_inputs=cold.u)
    assert warm.attempts == 2 and warm.messages[0].startswith("primary[warm start]")
    assert warm.cost <= cold.cost + 1e-12
