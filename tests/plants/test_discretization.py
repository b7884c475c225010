"""The discrete plant against scipy's Radau (rtol 1e-10) on the sampled distribution."""

import numpy as np
import pytest

from plants.discretization import BatchPlant
from plants.sampling import draw_scenarios
from tests.reference import cstr_rhs, radau_trajectories, reactor_jacobian, reactor_rhs, van_der_pol_rhs

TOLERANCE = 1e-4


def _random_admissible_inputs(model, n, horizon, rng):
    """Half uniform in U, half bang-bang (the optimal inputs' shape): both stress it.
    (n, N) for a single input, (n, N, n_u) for several."""
    lo, hi = np.asarray(model.input_lower), np.asarray(model.input_upper)
    u = rng.uniform(lo, hi, size=(n, horizon, model.n_u))
    bang = rng.random((n // 2, horizon, model.n_u)) < 0.5
    u[: n // 2] = np.where(bang, lo, hi)
    return u[..., 0] if model.n_u == 1 else u


def test_reactor_discretization_matches_radau_on_sampled_distribution(reactor):
    n = 50
    draws = draw_scenarios(reactor, seed=2024, scenario_ids=range(n))
    u = _random_admissible_inputs(reactor, n, reactor.horizon, np.random.default_rng(7))
    reference = radau_trajectories(reactor_rhs, draws.x0, u, draws.w, reactor.dt, jacobian=reactor_jacobian)
    x, _, _ = BatchPlant(reactor).simulate(draws.x0, u[..., None], draws.w)
    error = np.abs(x - reference).max(axis=(1, 2))
    print(f"reactor: worst max-abs state error {error.max():.3e}, median {np.median(error):.3e}")
    assert error.max() < TOLERANCE


def test_reactor_single_rk4_step_per_period_is_not_enough(reactor):
    """The check above can fail: one RK4 step per 0.02 s diverges on this distribution."""
    n = 50
    draws = draw_scenarios(reactor, seed=2024, scenario_ids=range(n))
    u = np.full((n, 60, 1), reactor.input_upper[0])
    x, _, _ = BatchPlant(reactor, substeps=1).simulate(draws.x0, u, draws.w)
    reference = radau_trajectories(reactor_rhs, draws.x0, u[..., 0], draws.w, reactor.dt, jacobian=reactor_jacobian)
    with np.errstate(invalid="ignore"):
        error = np.nan_to_num(np.abs(x - reference), nan=np.inf).max()
    assert error > TOLERANCE


def test_van_der_pol_discretization_matches_radau(van_der_pol):
    n = 50
    draws = draw_scenarios(van_der_pol, seed=5, scenario_ids=range(n))
    u = _random_admissible_inputs(van_der_pol, n, van_der_pol.horizon, np.random.default_rng(3))
    reference = radau_trajectories(van_der_pol_rhs, draws.x0, u, draws.w, van_der_pol.dt)
    x, _, _ = BatchPlant(van_der_pol).simulate(draws.x0, u[..., None], draws.w)
    assert np.abs(x - reference).max() < TOLERANCE


@pytest.fixture(scope="module")
def cstr_reference(cstr):
    """50 sampled scenarios under random inputs, both at once, bang-bang between do-mpc's
    bounds or anywhere in them, and their Radau trajectories (a minute: no Jacobian)."""
    n = 50
    draws = draw_scenarios(cstr, seed=11, scenario_ids=range(n))
    u = _random_admissible_inputs(cstr, n, cstr.horizon, np.random.default_rng(5))
    return draws, u, radau_trajectories(cstr_rhs, draws.x0, u, draws.w, cstr.dt)


def _relative_error(x, reference):
    # Temperatures are of order 100 and concentrations of order 1.
    return (np.abs(x - reference) / np.maximum(1.0, np.abs(reference))).max(axis=(1, 2))


def test_cstr_discretization_matches_radau_on_sampled_distribution(cstr, cstr_reference):
    draws, u, reference = cstr_reference
    x, _, _ = BatchPlant(cstr).simulate(draws.x0, u, draws.w)
    error = _relative_error(x, reference)
    print(f"cstr: worst max-rel state error {error.max():.3e}, median {np.median(error):.3e}")
    assert error.max() < TOLERANCE


def test_cstr_fewer_substeps_are_not_enough(cstr, cstr_reference):
    """The check above can fail: 4 RK4 steps per period miss it on this distribution."""
    draws, u, reference = cstr_reference
    x, _, _ = BatchPlant(cstr, substeps=4).simulate(draws.x0, u, draws.w)
    assert _relative_error(x, reference).max() > TOLERANCE


def test_one_call_rollout_equals_the_step_by_step_plant(reactor):
    """simulate's mapaccum rollout is the same arithmetic as step / measure / stage_cost."""
    plant = BatchPlant(reactor)
    draws = draw_scenarios(reactor, seed=3, scenario_ids=range(5))
    u = np.random.default_rng(0).uniform(0.049, 0.449, (5, 40, 1))
    x, y, cost = plant.simulate(draws.x0, u, draws.w)
    x_ref = np.empty_like(x)
    y_ref = np.empty_like(y)
    x_ref[:, 0], cost_ref = draws.x0, np.zeros(5)
    for k in range(40):
        y_ref[:, k] = plant.measure(x_ref[:, k], u[:, k], draws.w)
        x_ref[:, k + 1] = plant.step(x_ref[:, k], u[:, k], draws.w)
        cost_ref += plant.stage_cost(x_ref[:, k + 1], u[:, k], draws.w)
    y_ref[:, 40] = plant.measure(x_ref[:, 40], u[:, 39], draws.w)
    np.testing.assert_array_equal(x, x_ref)
    np.testing.assert_array_equal(y, y_ref)
    np.testing.assert_allclose(cost, cost_ref, rtol=1e-14)
