"""The deterministic OCP: a reactor solve checked by an independent re-simulation."""

import numpy as np
import pytest

from optimal_control.ocp import FAILED, SOLVED, OcpSolver
from tests.reference import radau_trajectories, reactor_jacobian, reactor_rhs

X0 = np.array([0.256, 0.190, 0.036])
W = np.array([5700.0, 519.5, 0.631])


@pytest.fixture(scope="module")
def reactor_solver(reactor):
    return OcpSolver(reactor)


def test_reactor_solve_cost_agrees_with_independent_resimulation(reactor, reactor_solver):
    solution = reactor_solver.solve(X0, W)
    assert solution.outcome == SOLVED, solution.messages
    assert solution.u.shape == (reactor.horizon, 1)
    assert np.all(solution.u >= reactor.input_lower[0] - 1e-9)
    assert np.all(solution.u <= reactor.input_upper[0] + 1e-9)
    # Re-simulate the optimal inputs with scipy's Radau and sum the paper's cost.
    x_ref = radau_trajectories(
        reactor_rhs, X0[None], solution.u[None, :, 0], W[None], reactor.dt, jacobian=reactor_jacobian
    )[0]
    cost_ref = -x_ref[1:, 1].sum()
    print(f"J* = {solution.cost:.6f}, independent re-simulation {cost_ref:.6f}")
    assert solution.cost == pytest.approx(cost_ref, rel=1e-5)
    np.testing.assert_allclose(solution.x, x_ref, atol=1e-4)
    np.testing.assert_array_equal(solution.y[:, 0], solution.x[:, 1])
    assert solution.iterations > 0 and solution.solve_time > 0


def test_reactor_optimum_beats_every_constant_input(reactor, reactor_solver):
    """A solver that returns a feasible but poor point would fail this."""
    solution = reactor_solver.solve(X0, W)
    for level in np.linspace(reactor.input_lower[0], reactor.input_upper[0], 9):
        u = np.full((1, reactor.horizon, 1), level)
        _, _, cost = reactor_solver.plant.simulate(X0[None], u, W[None])
        assert solution.cost < cost[0]


class CountingSolver(OcpSolver):
    """Counts the solver instances built per variant (the ~20 ms step reuse saves)."""

    def _new_solver(self, variant):
        self.built = [*getattr(self, "built", []), variant]
        return super()._new_solver(variant)


def test_solver_is_reused_across_scenarios(van_der_pol):
    solver = CountingSolver(van_der_pol, horizon=10, nlp_solver="ipopt")  # its own: nothing shared
    solutions = [solver.solve(np.array([a, 0.0]), np.array([1.0])) for a in (0.2, 0.6, 1.0)]
    assert all(solution.outcome == "solved" for solution in solutions), [s.outcome for s in solutions]
    assert solver.built == ["primary"]


def test_numerical_failure_is_recorded_not_raised(van_der_pol):
    solver = OcpSolver(van_der_pol, ipopt_options={"max_iter": 1}, nlp_solver="ipopt")
    solution = solver.solve(np.array([1.0, -0.5]), np.array([1.0]))
    assert solution.outcome == FAILED
    assert solution.attempts == 2
    assert [m.split(":")[0] for m in solution.messages] == ["primary[mid]", "fallback[upper]"]
    assert "Maximum_Iterations_Exceeded" in solution.return_status
    assert np.all(np.isnan(solution.u)) and np.isnan(solution.cost)


def test_failed_fatrop_is_rescued_by_ipopt_then_recorded(van_der_pol):
    solver = OcpSolver(van_der_pol, horizon=20, fatrop_options={"max_iter": 1}, ipopt_options={"max_iter": 1})
    solution = solver.solve(np.array([1.0, -0.5]), np.array([1.0]))
    assert [m.split(":")[0] for m in solution.messages] == ["primary[mid]", "ipopt[mid]", "fallback[upper]"]
    assert solution.messages[0].endswith("Fatrop_Failed")
    assert solution.outcome == FAILED and solution.start == -1

    rescued = OcpSolver(van_der_pol, horizon=20, fatrop_options={"max_iter": 1})
    solution = rescued.solve(np.array([1.0, -0.5]), np.array([1.0]))
    assert solution.outcome == "solved_on_fallback" and solution.attempts == 2
    assert solution.return_status == "Solve_Succeeded"


def test_fatrop_and_ipopt_solve_the_same_nlp(reactor, reactor_solver):
    """Both converge; their local optima differ here by 0.3 %, as J* does with the guess."""
    by_fatrop = reactor_solver.solve(X0, W)
    by_ipopt = OcpSolver(reactor, nlp_solver="ipopt").solve(X0, W)
    assert by_fatrop.return_status == "Fatrop_Succeeded" and by_ipopt.outcome == SOLVED
    assert by_fatrop.cost == pytest.approx(by_ipopt.cost, rel=1e-2)


def test_multistart_keeps_the_lowest_cost_and_records_the_spread(reactor):
    guesses = ("mid", "upper", "lower")
    singles = [OcpSolver(reactor, initial_guesses=(g,)).solve(X0, W) for g in guesses]
    best = OcpSolver(reactor, initial_guesses=guesses).solve(X0, W)
    costs = [s.cost for s in singles]
    assert best.cost == min(costs)
    assert best.start == int(np.argmin(costs))
    assert best.start_cost_spread == pytest.approx(max(costs) - min(costs))
    assert best.attempts == 3 and singles[0].start_cost_spread == 0.0


def test_unknown_initial_guess_is_rejected(van_der_pol):
    with pytest.raises(ValueError, match="initial_guesses"):
        OcpSolver(van_der_pol, initial_guesses=("mid", "zigzag"))


def test_fallback_rescues_a_failed_primary(van_der_pol):
    """max_iter 6 stops the primary from x0 = (1, 0) (IPOPT needs 12 iterations there
    with its default budget); the fallback, twice the budget from ``u`` at the upper
    bound, finds the very optimum the unhurried solver finds, and the solution says so."""
    x0, w = np.array([1.0, 0.0]), np.array([1.0])
    hurried = OcpSolver(van_der_pol, horizon=10, ipopt_options={"max_iter": 6}, nlp_solver="ipopt")
    unhurried = OcpSolver(van_der_pol, horizon=10, nlp_solver="ipopt").solve(x0, w)
    rescued = hurried.solve(x0, w)
    assert unhurried.outcome == "solved" and unhurried.iterations > 6
    assert rescued.outcome == "solved_on_fallback" and rescued.succeeded
    assert rescued.messages == ["primary[mid]: Maximum_Iterations_Exceeded", "fallback[upper]: Solve_Succeeded"]
    assert rescued.attempts == 2 and rescued.start == -1
    assert rescued.cost == pytest.approx(unhurried.cost, rel=1e-8)
    np.testing.assert_allclose(rescued.u, unhurried.u, atol=1e-4)  # the cost is flat near its optimum
    assert np.all(np.isfinite(rescued.x)) and np.all(np.isfinite(rescued.y))
    easy = hurried.solve(np.array([0.2, 0.0]), w)  # 6 iterations are enough here: no rescue
    assert easy.outcome == "solved" and easy.attempts == 1 and easy.start == 0


def test_bad_horizon_is_rejected(van_der_pol):
    with pytest.raises(ValueError, match="horizon: must be >= 1"):
        OcpSolver(van_der_pol, horizon=0)
