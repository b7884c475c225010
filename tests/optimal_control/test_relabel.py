"""Relabels (optimal_control.relabel, ``OcpSolver.solve(..., fixed_inputs=...)``) on the paper's
reactor: the OCP from a visited state, with the inputs that led there fixed."""

import numpy as np
import pytest

from optimal_control.ocp import OcpSolver
from optimal_control.relabel import applied_digest, relabel_rows, switch_schedule
from plants.model import get_model
from plants.sampling import draw_scenarios

REACTOR = get_model("parallel_reactor")


@pytest.fixture(scope="module")
def solver():
    return OcpSolver(REACTOR)


@pytest.fixture(scope="module")
def scenarios():
    return draw_scenarios(REACTOR, 0, np.arange(3))


@pytest.mark.parametrize("index, k, same_inputs", [(0, 60, False), (1, 125, False), (2, 200, True), (2, 30, True)])
def test_a_relabel_from_a_state_on_the_optimal_trajectory_reproduces_the_optimal_inputs(
    solver, scenarios, index, k, same_inputs
):
    """Bellman: the optimum's tail is optimal from the state it reaches, so the relabel
    (first start: the optimum itself) is as good, to the solver's tolerance, or better
    where another start finds a better tail (J* is a local optimum: measured on
    scenario 0 at k = 60, by 0.03 %).  Its inputs are the optimum's where the tail's
    optimum is sharp (scenario 2); scenario 1's cost is flat in a switching time
    (inputs 0.4 apart at one step, cost equal to 1e-7)."""
    x0, w = scenarios.x0[index], scenarios.w[index]
    optimum = solver.solve(x0, w)
    relabel = solver.solve(x0, w, fixed_inputs=optimum.u[:k], initial_inputs=optimum.u)
    assert relabel.succeeded, relabel.messages
    np.testing.assert_array_equal(relabel.u[:k], optimum.u[:k])  # fixed exactly, not to a tolerance
    np.testing.assert_allclose(relabel.x[: k + 1], optimum.x[: k + 1], rtol=0, atol=1e-12)
    # The solvers' tolerance (1e-8 on the KKT conditions) was measured to move the cost by
    # up to 1e-7 relative: the interior-point iterates first leave the optimum's active bounds.
    assert relabel.cost <= optimum.cost + 1e-6 * abs(optimum.cost)
    if same_inputs:
        assert relabel.cost == pytest.approx(optimum.cost, rel=1e-6)
        np.testing.assert_allclose(relabel.u[k:], optimum.u[k:], rtol=0, atol=1e-3)


def test_a_relabel_does_not_depend_on_what_its_process_solved_before(scenarios):
    """fatrop's instance keeps state across solves whose bounds differ: a relabel runs on
    an instance of its own, and the shared instance's plain solves stay as they were."""
    x0, w = scenarios.x0, scenarios.w
    prefix = np.full((80, 1), 0.3)
    fresh = OcpSolver(REACTOR).solve(x0[0], w[0], fixed_inputs=prefix)
    busy = OcpSolver(REACTOR)
    plain_before = busy.solve(x0[1], w[1])
    busy.solve(x0[2], w[2], fixed_inputs=np.full((150, 1), 0.1))
    after = busy.solve(x0[0], w[0], fixed_inputs=prefix)
    plain_after = busy.solve(x0[1], w[1])
    assert after.cost == fresh.cost and np.array_equal(after.u, fresh.u)
    assert plain_after.cost == plain_before.cost and np.array_equal(plain_after.u, plain_before.u)


def test_a_relabel_equals_a_direct_shrinking_horizon_solve_from_the_same_state(solver):
    """Off the optimal trajectory (a prefix no optimum would apply): the relabel's tail is
    the optimum of the horizon-(N - k) problem from the state the prefix reached, which
    the stage-weighted NLP solves directly.  Both reach local optima: over 6 scenarios x
    k in (40, 100, 170, 220), 18 of 24 agreed to 1e-8 and 6 found different tails (3
    better, 3 worse, up to 0.23 %; benchmarks/relabel.py measures it on more); these
    cases are among the 18."""
    draws = draw_scenarios(REACTOR, 0, np.arange(4))
    shrinking = OcpSolver(REACTOR, stage_weighted=True)
    lower, upper = REACTOR.input_lower[0], REACTOR.input_upper[0]
    for index, k in [(0, 170), (1, 220), (2, 40), (3, 100)]:
        x0, w = draws.x0[index], draws.w[index]
        prefix = np.where(np.arange(k)[:, None] % 30 < 15, upper, lower + 0.2 * (upper - lower))
        relabel = solver.solve(x0, w, fixed_inputs=prefix)
        assert relabel.succeeded, relabel.messages
        state = relabel.x[k]
        direct = shrinking.solve(state, w, remaining=REACTOR.horizon - k)
        assert direct.succeeded, direct.messages
        np.testing.assert_allclose(direct.x[0], state, rtol=0, atol=1e-12)
        _, _, prefix_cost = solver.plant.simulate(x0[None], prefix[None], w[None])
        tail_cost = relabel.cost - prefix_cost[0]
        assert tail_cost == pytest.approx(direct.cost, rel=1e-6, abs=1e-8)
        np.testing.assert_allclose(relabel.u[k:], direct.u, rtol=0, atol=1e-3)
        np.testing.assert_allclose(relabel.x[k:], direct.x, rtol=0, atol=1e-6)


def test_fixed_inputs_are_checked_before_any_solve(solver, scenarios):
    x0, w = scenarios.x0[0], scenarios.w[0]
    with pytest.raises(ValueError, match="fixed_inputs: must lie in U"):
        solver.solve(x0, w, fixed_inputs=np.full((5, 1), REACTOR.input_upper[0] + 1.0))
    with pytest.raises(ValueError, match="fixed_inputs: at most N - 1"):
        solver.solve(x0, w, fixed_inputs=np.zeros((REACTOR.horizon, 1)))
    with pytest.raises(ValueError, match="fixed_inputs: every input must be a finite"):
        solver.solve(x0, w, fixed_inputs=np.array([[np.nan]]))


def test_relabel_rows_keep_the_applied_prefix_of_each_switch_time():
    applied = np.arange(2 * 6, dtype=float).reshape(2, 6, 1)
    rows = relabel_rows(applied, [2, 4])
    np.testing.assert_array_equal(rows.source, [0, 0, 1, 1])
    np.testing.assert_array_equal(rows.switch_time, [2, 4, 2, 4])
    np.testing.assert_array_equal(rows.applied[1], applied[0])
    np.testing.assert_array_equal(rows.applied[2], applied[1])
    with pytest.raises(ValueError, match="switch_times"):
        relabel_rows(applied, [0, 3])
    with pytest.raises(ValueError, match="switch_times"):
        relabel_rows(applied, [3, 3])


def test_switch_schedule_and_digest():
    assert switch_schedule(250, 50) == [50, 100, 150, 200]
    assert switch_schedule(250, 100, first=10) == [10, 110, 210]
    with pytest.raises(ValueError, match="switch_stride"):
        switch_schedule(250, 0)
    with pytest.raises(ValueError, match="first switch"):
        switch_schedule(250, 10, first=250)
    applied = np.linspace(0, 1, 12).reshape(2, 6, 1)
    assert applied_digest(applied) == applied_digest(applied.copy())
    changed = applied.copy()
    changed[1, 5, 0] += 1e-15
    assert applied_digest(changed) != applied_digest(applied)
    assert applied_digest(applied.reshape(2, 1, 6)) != applied_digest(applied)
