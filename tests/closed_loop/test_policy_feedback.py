"""Feature maps, the Kalman filters and the policy feedback of (estimated) state, w and k,
on cases with a known answer."""

import numpy as np
import pytest
from sklearn.ensemble import RandomForestRegressor

from closed_loop.controllers import OpenLoopReplay, PolicyFeedback, simulate_controllers
from closed_loop.estimation import KalmanSettings, MapAnchor, identifiability, kalman_filter, parameter_prior
from closed_loop.features import FEATURE_MAPS, FeatureMap, OnlineFeatures, closed_loop_outputs, trajectory_features
from closed_loop.feedback import output_noise
from learning.export import OutputFeedback, export_controller, load_controller
from learning.learners import FittedController
from optimal_control.campaign import CampaignSpec
from plants.discretization import BatchPlant
from plants.sampling import draw_scenarios
from storage.store import TrajectoryStore
from storage.training import derive_training_set
from tasks.solving import solve_chunk


def _store(root, name, chunk_size, **fields):
    spec = CampaignSpec(model="van_der_pol", horizon=20, n_scenarios=12, seed=3, **fields)
    store = TrajectoryStore.create(str(root / f"{name}.zarr"), spec, chunk_size=chunk_size)
    for chunk in store.pending_chunks():
        solve_chunk(store.url, chunk)
    return store.load()


@pytest.fixture(scope="module")
def chunked_stores(tmp_path_factory):
    root = tmp_path_factory.mktemp("feature-stores")
    return _store(root, "by3", 3), _store(root, "by8", 8)


@pytest.mark.parametrize("name", FEATURE_MAPS)
def test_a_feature_map_gives_the_same_training_set_whatever_the_chunking(chunked_stores, name):
    feature_map = FeatureMap(name, M=3, kalman=KalmanSettings(sigma_y=0.05))
    sets = [derive_training_set(ds, 3, 15, targets="inputs", feature_map=feature_map) for ds in chunked_stores]
    np.testing.assert_array_equal(sets[0].features, sets[1].features)
    np.testing.assert_array_equal(sets[0].targets, sets[1].targets)
    np.testing.assert_array_equal(sets[0].k, sets[1].k)
    assert sets[0].features.shape[1] == len(sets[0].feature_names)


def test_the_window_map_is_the_paper_window(chunked_stores):
    ds = chunked_stores[0]
    paper = derive_training_set(ds, 4, 10, targets="inputs")
    mapped = derive_training_set(ds, 4, 10, targets="inputs", feature_map=FeatureMap("window+clock", M=4))
    np.testing.assert_allclose(mapped.features[:, :-1], paper.features, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(mapped.features[:, -1], paper.k)


def test_state_w_clock_features_are_the_stored_state_w_and_time(chunked_stores, van_der_pol):
    ds = chunked_stores[0]
    samples = derive_training_set(ds, 0, 20, targets="inputs", feature_map=FeatureMap("state+w+clock"))
    first = samples.scenario == samples.scenario[0]
    x = ds.x.sel(scenario=samples.scenario[0]).values[:20]
    theta = ds.w.sel(scenario=samples.scenario[0]).values / np.asarray(van_der_pol.w_nominal) - 1
    np.testing.assert_array_equal(samples.features[first, :2], x)
    np.testing.assert_allclose(samples.features[first, 2], theta[0])
    np.testing.assert_array_equal(samples.features[first, 3], np.arange(20))


def test_the_policy_of_state_w_and_k_reproduces_the_stored_optima(chunked_stores, van_der_pol):
    """By the principle of optimality u*_k is a function of (x_k, w, k): a forest grown
    to purity on the stored trajectories reproduces their inputs, and in closed loop (the
    oracle reads the true state and w) their costs."""
    ds = chunked_stores[0]
    feature_map = FeatureMap("state+w+clock")
    samples = derive_training_set(ds, 0, 20, targets="inputs", feature_map=feature_map)
    forest = RandomForestRegressor(n_estimators=10, bootstrap=False, random_state=0).fit(
        samples.features, samples.targets[:, 0]
    )
    # sklearn compares in float32: a sample can fall on a neighbour split by ~1e-7.
    assert np.max(np.abs(forest.predict(samples.features) - samples.targets[:, 0])) < 1e-6

    runs = simulate_controllers(
        van_der_pol,
        [PolicyFeedback("oracle", lambda f: forest.predict(f)[:, None], feature_map)],
        ds.x0.values,
        ds.w.values,
        horizon=20,
    )
    np.testing.assert_allclose(runs["oracle"].cost, ds.cost.values, rtol=1e-6)
    assert runs["oracle"].knows.label() == "outputs + state, w"


@pytest.fixture(scope="module")
def excited_van_der_pol(van_der_pol):
    """Noise-free outputs of sampled oscillators under a seeded bang-bang input."""
    horizon = 60
    draws = draw_scenarios(van_der_pol, 7, range(6))
    u = np.repeat(np.random.default_rng(1).choice([-1.0, 1.0], size=(6, horizon // 5, 1)), 5, axis=1)
    x, _, _ = BatchPlant(van_der_pol).simulate(draws.x0, u, draws.w)
    return draws, u, x, closed_loop_outputs(van_der_pol, x, u, draws.w)


@pytest.mark.parametrize("kind", ["ekf", "ukf"])
def test_a_kalman_filter_recovers_state_and_w_where_the_outputs_identify_them(van_der_pol, excited_van_der_pol, kind):
    draws, u, x, y = excited_van_der_pol
    for j in range(len(draws.w)):
        # The identifiability check: full rank, mu known to better than 1 % from the outputs.
        info = identifiability(van_der_pol, draws.x0[j], draws.w[j], u[j], sigma_y=1e-3)
        assert info["singular_values"].min() > 1e-3 and info["std"]["mu/mu0"] < 0.01
    x_hat, w_hat = kalman_filter(van_der_pol, KalmanSettings(sigma_y=1e-3, kind=kind)).run(y, u)
    np.testing.assert_allclose(x_hat[:, -1], x[:, -1], atol=2e-3)
    np.testing.assert_allclose(w_hat[:, -1] / draws.w, 1.0, atol=0.01)
    # At k = 0 only y_0 is known: w is the prior's mean.
    mean, _ = parameter_prior(np.asarray(van_der_pol.w_sigma), "log")
    np.testing.assert_allclose(w_hat[:, 0, 0], van_der_pol.w_nominal[0] * np.exp(mean[0]), rtol=1e-9)


ANCHORED = KalmanSettings(sigma_y=0.05, anchor_steps=(15, 40), anchor_sigma_y=1e-3)


def test_the_map_anchor_recovers_state_and_w_that_a_prior_trusting_filter_misses(van_der_pol, excited_van_der_pol):
    """An EKF told sigma_y = 0.05 barely moves off the prior of mu in 40 steps; restarted from
    the MAP of all 41 noise-free outputs it has the true state and mu (identifiable: see above)."""
    draws, u, x, y = excited_van_der_pol
    plain = kalman_filter(van_der_pol, KalmanSettings(sigma_y=0.05))
    anchored = kalman_filter(van_der_pol, ANCHORED)
    _, w_plain = plain.run(y[:, :41], u[:, :40])
    x_hat, w_hat = anchored.run(y[:, :41], u[:, :40])
    assert np.abs(w_plain[:, -1] / draws.w - 1).max() > 0.02
    np.testing.assert_allclose(x_hat[:, 40], x[:, 40], atol=1e-4)
    np.testing.assert_allclose(w_hat[:, 40] / draws.w, 1.0, atol=1e-3)
    # Before the first anchor it is the plain filter; after the restart the covariance is the MAP's.
    np.testing.assert_allclose(w_hat[:, :15], w_plain[:, :15], rtol=1e-12)
    assert np.all(np.sqrt(anchored.p[:, -1, -1]) < 0.01)


def test_the_map_residual_jacobian_is_the_derivative_of_its_residuals(van_der_pol, excited_van_der_pol):
    draws, u, x, y = excited_van_der_pol
    kalman = kalman_filter(van_der_pol, ANCHORED)
    kalman.start(1)
    anchor = MapAnchor(kalman)
    z0 = np.concatenate([draws.x0[0], np.log(draws.w[0] / van_der_pol.w_nominal)]) + 0.01
    residuals, jacobian, z_k, sensitivity = anchor.trajectory(z0, y[0, :41], u[0, :40])
    for i in range(z0.size):
        step = np.zeros_like(z0)
        step[i] = 1e-6
        plus, _, z_plus, _ = anchor.trajectory(z0 + step, y[0, :41], u[0, :40])
        minus, _, z_minus, _ = anchor.trajectory(z0 - step, y[0, :41], u[0, :40])
        np.testing.assert_allclose((plus - minus) / 2e-6, jacobian[:, :, i], rtol=1e-5, atol=1e-3)
        np.testing.assert_allclose((z_plus - z_minus) / 2e-6, sensitivity[:, i], rtol=1e-5, atol=1e-7)
    # z_k is the plant's state after the 40 inputs from x_0.
    w = np.asarray(van_der_pol.w_nominal) * np.exp(z0[2:])
    x_k, _, _ = BatchPlant(van_der_pol).simulate(z0[None, :2], u[:1, :40], w[None])
    np.testing.assert_allclose(z_k[:2], x_k[0, -1], rtol=1e-10)


def test_the_map_cost_at_the_truth_is_the_prior_s_on_exact_outputs(van_der_pol, excited_van_der_pol):
    """MapAnchor.cost, what scripts/tail_diagnosis.py compares at the estimate and at the truth:
    on noise-free outputs the truth fits them exactly, so its cost is the prior's term alone,
    and the solve lands at or below it."""
    draws, u, x, y = excited_van_der_pol
    kalman = kalman_filter(van_der_pol, ANCHORED)
    kalman.start(1)
    anchor = MapAnchor(kalman)
    truth = np.concatenate([draws.x0[0], np.log(draws.w[0] / van_der_pol.w_nominal)])
    prior = 0.5 * np.sum(((truth[2:] - anchor.theta_mean) / anchor.theta_std) ** 2)
    pull = 0.5 * MapAnchor.PULL * np.sum(((truth[:2] - anchor.centre) / anchor.width) ** 2)
    np.testing.assert_allclose(anchor.cost(truth, y[0, :41], u[0, :40]), prior + pull, rtol=1e-6, atol=1e-9)
    solved = anchor.solve(y[0, :41], u[0, :40], kalman.z_prior)
    assert solved is not None
    assert anchor.cost(solved[0], y[0, :41], u[0, :40]) <= prior + pull + 1e-9


def test_an_anchored_filter_gives_each_scenario_the_same_estimate_in_any_batch(van_der_pol, excited_van_der_pol):
    draws, u, x, y = excited_van_der_pol
    together = kalman_filter(van_der_pol, ANCHORED).run(y[:, :41], u[:, :40])
    for j in (0, 4):
        alone = kalman_filter(van_der_pol, ANCHORED).run(y[j : j + 1, :41], u[j : j + 1, :40])
        for batch, single in zip(together, alone, strict=True):
            np.testing.assert_allclose(single[0], batch[j], rtol=1e-12, atol=1e-14)


def test_the_online_features_are_the_training_features_of_the_trajectory_run(van_der_pol, excited_van_der_pol):
    draws, u, x, y = excited_van_der_pol
    feature_map = FeatureMap("estimate+clock", kalman=KalmanSettings(sigma_y=0.01))
    expected = trajectory_features(feature_map, van_der_pol, x, u, draws.w, y=y)
    online = OnlineFeatures(feature_map, van_der_pol)
    online.start(len(draws.w))
    for k in range(31):
        np.testing.assert_allclose(online.at(k, y[:, : k + 1], u[:, :k]), expected[:, k], rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("kalman", [KalmanSettings(sigma_y=0.05), ANCHORED], ids=["ekf", "anchored"])
def test_an_exported_estimator_controller_gives_the_same_inputs(tmp_path, van_der_pol, chunked_stores, kalman):
    ds = chunked_stores[0]
    feature_map = FeatureMap("estimate+clock", kalman=kalman)
    samples = derive_training_set(ds, 0, 20, targets="inputs", feature_map=feature_map)
    forest = RandomForestRegressor(n_estimators=5, max_leaf_nodes=30, random_state=0).fit(
        samples.features, samples.targets[:, 0]
    )
    controller = FittedController(
        estimator=forest,
        learner="rf_regressor",
        target_kind="inputs",
        M=0,
        bins=None,
        input_lower=np.asarray(van_der_pol.input_lower),
        input_upper=np.asarray(van_der_pol.input_upper),
        feature_map=feature_map,
        model_name="van_der_pol",
    )
    runs = simulate_controllers(
        van_der_pol, [PolicyFeedback("learned", controller, feature_map)], ds.x0.values[:3], ds.w.values[:3], horizon=20
    )
    loaded = load_controller(export_controller(controller, tmp_path / "ctl", output_names=["position"], dt=0.1))
    assert loaded.feature_map == feature_map and loaded.model_name == "van_der_pol"
    for j in range(3):
        runtime = OutputFeedback(loaded)
        applied = [runtime.step(y_k) for y_k in runs["learned"].y[j, :20]]
        np.testing.assert_allclose(np.asarray(applied), runs["learned"].u[j], rtol=0, atol=1e-12)


def test_bad_filter_and_feature_settings_are_refused():
    with pytest.raises(ValueError, match="sigma_y"):
        KalmanSettings(sigma_y=0)
    with pytest.raises(ValueError, match="kind"):
        KalmanSettings(kind="particle")
    for steps in [(20, 10), (0, 5), (5, 5)]:
        with pytest.raises(ValueError, match="anchor_steps"):
            KalmanSettings(anchor_steps=steps)
    with pytest.raises(ValueError, match="anchor_sigma_y"):
        KalmanSettings(anchor_sigma_y=0.0)
    with pytest.raises(ValueError, match="anchor_evaluations"):
        KalmanSettings(anchor_evaluations=0)
    with pytest.raises(ValueError, match="anchor_covariance"):
        KalmanSettings(anchor_covariance="prior")
    with pytest.raises(ValueError, match="feature_map"):
        FeatureMap("windows")
    with pytest.raises(ValueError, match="M"):
        FeatureMap("window", M=True)


def test_output_noise_depends_on_seed_and_scenario_only():
    whole = output_noise(0.01, 5, [3, 4, 9], 20, 2)
    np.testing.assert_array_equal(output_noise(0.01, 5, [9], 20, 2)[0], whole[2])
    assert whole.shape == (3, 21, 2) and not np.array_equal(whole, output_noise(0.01, 6, [3, 4, 9], 20, 2))
    assert abs(whole.std() - 0.01) < 0.002
    np.testing.assert_array_equal(output_noise(0.0, 5, [3], 20, 1), 0.0)
    with pytest.raises(ValueError, match="sigma_y"):
        output_noise(-1.0, 5, [3], 20, 1)


def test_controllers_see_the_noisy_outputs_and_the_plant_pays_the_true_cost(van_der_pol, chunked_stores):
    ds = chunked_stores[0]
    x0, w = ds.x0.values[:4], ds.w.values[:4]
    replay = ds.u.values[:4, :20]
    noise = output_noise(0.05, 1, ds.scenario.values[:4], 20, 1)
    seen = []

    class Recorder(OpenLoopReplay):
        def act(self, observation):
            seen.append(observation.y[:, -1].copy())
            return super().act(observation)

    noisy = simulate_controllers(van_der_pol, [Recorder("r", replay)], x0, w, horizon=20, output_noise=noise)["r"]
    exact = simulate_controllers(van_der_pol, [OpenLoopReplay("r", replay)], x0, w, horizon=20)["r"]
    np.testing.assert_array_equal(noisy.cost, exact.cost)  # an open loop does not read the outputs
    np.testing.assert_allclose(noisy.y, exact.y + noise, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.stack(seen, axis=1), noisy.y[:, :20], rtol=0, atol=0)
    with pytest.raises(ValueError, match="output_noise"):
        simulate_controllers(van_der_pol, [OpenLoopReplay("r", replay)], x0, w, horizon=20, output_noise=noise[:, :5])
