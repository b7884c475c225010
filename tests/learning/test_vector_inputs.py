"""Learners of a plant with two inputs: per-input classes (one label per combination)
and a regressor of both inputs, from a real two-input store to the exported runtime."""

import numpy as np
import pytest

from closed_loop.simulation import simulate_closed_loop
from learning.export import OutputFeedback, export_controller, load_controller
from learning.learners import ForestPredictor, fit_learner
from plants.labels import InputBins, PerInputBins
from storage.training import derive_training_set
from tasks.evaluation import fit_on_store

PUMP_BINS = PerInputBins((InputBins((40.0,), (5.0, 100.0)), InputBins((-4.0,), (-8.5, 0.0))))


@pytest.fixture(scope="module")
def cstr_store(tmp_path_factory):
    from optimal_control.campaign import CampaignSpec
    from storage.store import TrajectoryStore
    from tasks.solving import solve_chunk

    spec = CampaignSpec(model="cstr", n_scenarios=8, seed=4, horizon=20)
    store = TrajectoryStore.create(str(tmp_path_factory.mktemp("cstr") / "c.zarr"), spec, chunk_size=8)
    solve_chunk(store.url, 0)
    return store.load()


def test_per_input_classes_of_a_two_input_store(cstr_store):
    ts = derive_training_set(cstr_store, 3, 10, targets="classes", bins=PUMP_BINS)
    u = cstr_store["u"].values[:, 3:13].reshape(-1, 2)
    solved = np.isin(cstr_store["status"].values, (1, 2))
    assert solved.all(), "every small CSTR scenario solves"
    np.testing.assert_array_equal(ts.targets, PUMP_BINS.label(u))
    assert set(np.unique(ts.targets)) <= set(PUMP_BINS.classes)
    with pytest.raises(ValueError, match=r"bins: classify 1 input\(s\), the store has 2"):
        derive_training_set(cstr_store, 3, 10, targets="classes", bins=InputBins())


def test_a_per_input_classifier_exports_and_steps_at_runtime(cstr_store, tmp_path, cstr):
    controller, _ = fit_on_store(cstr_store, 3, 10, "rf_classifier", 0, bins=PUMP_BINS, evaluate_splits=False)
    export_controller(controller, tmp_path / "ctl", output_names=["T_R", "T_K"], dt=cstr.dt)
    loaded = load_controller(tmp_path / "ctl")
    assert loaded.bins == PUMP_BINS
    x0, w = cstr_store["x0"].values[:2], cstr_store["w"].values[:2]
    batch = simulate_closed_loop(cstr, loaded, x0, w, M=3, horizon=20)
    assert batch.u.shape == (2, 20, 2)
    # Every applied input is one of the class values, per input.
    assert set(np.unique(batch.u[..., 0])) <= {5.0, 100.0} and set(np.unique(batch.u[..., 1])) <= {-8.5, 0.0}
    runtime = OutputFeedback(loaded)
    np.testing.assert_array_equal(np.array([runtime.step(batch.y[0, k]) for k in range(20)]), batch.u[0])


def test_a_regressor_of_both_inputs_exports_and_steps_at_runtime(cstr_store, tmp_path, cstr):
    controller, _ = fit_on_store(cstr_store, 3, 10, cstr.learner, 0, evaluate_splits=False)
    assert controller.target_kind == "inputs" and controller.estimator.n_outputs_ == 2
    export_controller(controller, tmp_path / "ctl", output_names=["T_R", "T_K"], dt=cstr.dt)
    loaded = load_controller(tmp_path / "ctl")
    x0, w = cstr_store["x0"].values[:2], cstr_store["w"].values[:2]
    batch = simulate_closed_loop(cstr, loaded, x0, w, M=3, horizon=20)
    assert np.all(batch.u >= np.asarray(cstr.input_lower)) and np.all(batch.u <= np.asarray(cstr.input_upper))
    assert len(np.unique(batch.u[..., 0])) > 2  # continuous values, not classes
    runtime = OutputFeedback(loaded)
    np.testing.assert_array_equal(np.array([runtime.step(batch.y[0, k]) for k in range(20)]), batch.u[0])


def test_the_fast_forest_predictor_is_sklearns_for_several_outputs():
    rng = np.random.default_rng(3)
    features = rng.normal(size=(1500, 6))
    targets = np.stack([np.sin(features[:, 0]) + features[:, 1], features[:, 2] * features[:, 3]], axis=1)
    forest, _ = fit_learner("rf_regressor", 2, features[:1000], targets[:1000])
    for x in (features[1000:], features[:1], features[:7].astype(np.float32)):
        np.testing.assert_array_equal(ForestPredictor(forest).predict(x), forest.predict(x))


def test_a_model_without_classes_refuses_a_classifier_by_default(cstr_store):
    with pytest.raises(ValueError, match="learner: model 'cstr' declares no input_bins; use a regressor"):
        fit_on_store(cstr_store, 3, 10, "rf_classifier", 0, evaluate_splits=False)
