import numpy as np
import pytest

from closed_loop.estimation import FullInformationEstimator, identifiability
from plants.discretization import BatchPlant
from plants.sampling import draw_scenarios

HORIZON = 60


@pytest.fixture(scope="module")
def excited(reactor):
    """Noise-free outputs of three sampled plants under inputs switching between the
    bounds of U every 10 steps (a persistently exciting, seeded input)."""
    draws = draw_scenarios(reactor, 5, range(3))
    rng = np.random.default_rng(0)
    u = np.repeat(rng.choice([0.049, 0.449], size=(3, HORIZON // 10, 1)), 10, axis=1)
    x, y, _ = BatchPlant(reactor).simulate(draws.x0, u, draws.w)
    return draws, u, x, y


@pytest.fixture(scope="module")
def estimator(reactor):
    return FullInformationEstimator(reactor, HORIZON, sigma_y=1e-4, compile=False)


def test_every_unknown_is_locally_identifiable_on_an_excited_trajectory(reactor, excited):
    draws, u, _, _ = excited
    for j in range(3):
        info = identifiability(reactor, draws.x0[j], draws.w[j], u[j])
        assert info["singular_values"].min() > 1e-4  # full rank: no blind direction
        # x2(0) is the first output; the rate constants w1, w2 are the weakest (60 steps).
        assert info["std"]["x2"] <= 1.01e-3
        assert info["std"]["w3/w30"] < info["std"]["w1/w10"]


def test_with_a_constant_input_at_steady_state_w_is_not_identifiable(reactor):
    # From the steady state of one input the outputs are constant: 6 unknowns, one number.
    from plants.discretization import BatchPlant

    w0 = np.asarray(reactor.w_nominal)
    u = np.full((1, 400, 1), 0.3)
    x, _, _ = BatchPlant(reactor).simulate(np.array([[0.3, 0.1, 0.2]]), u, w0[None])
    info = identifiability(reactor, x[0, -1], w0, u[0, :HORIZON])
    assert info["condition"] > 1e6


def test_the_estimator_recovers_state_and_parameters_from_noise_free_outputs(reactor, excited, estimator):
    draws, u, x, y = excited
    for j in range(3):
        estimate = estimator.estimate(y[j], u[j])
        assert estimate.succeeded
        np.testing.assert_allclose(estimate.x[-1], x[j, -1], atol=5e-4)
        np.testing.assert_allclose(estimate.x0[1], draws.x0[j, 1], atol=1e-5)  # x2(0) = y_0
        np.testing.assert_allclose(estimate.w / draws.w[j], 1.0, atol=0.03)


def test_with_one_output_the_estimate_is_the_prior(reactor, excited, estimator):
    draws, u, x, y = excited
    estimate = estimator.estimate(y[0, :1], u[0, :0])
    np.testing.assert_allclose(estimate.w, reactor.w_nominal, rtol=1e-6)
    np.testing.assert_allclose(estimate.x0[1], y[0, 0, 0], atol=1e-6)


def test_bad_estimator_inputs_are_rejected(reactor, estimator):
    with pytest.raises(ValueError, match="sigma_y"):
        FullInformationEstimator(reactor, 5, sigma_y=0, compile=False)
    with pytest.raises(ValueError, match="k\\+1 outputs and k inputs"):
        estimator.estimate(np.zeros((3, 1)), np.zeros((3, 1)))
