import operator

import numpy as np
import pytest
import skops.io
from sklearn.preprocessing import FunctionTransformer

from closed_loop.simulation import simulate_closed_loop
from learning.export import OutputFeedback, export_controller, load_controller
from learning.learners import fit_controller
from learning.sealed_directory import seal_directory
from plants.labels import PAPER_BINS
from plants.sampling import draw_scenarios


@pytest.fixture(scope="module")
def controller():
    rng = np.random.default_rng(0)
    windows = rng.uniform(0, 0.2, size=(400, 4))
    u = np.where(windows[:, 0] > windows[:, 3], 0.449, 0.049)
    return fit_controller(
        windows,
        PAPER_BINS.classify(u),
        np.repeat(np.arange(40), 10),
        M=3,
        input_lower=(0.049,),
        input_upper=(0.449,),
        bins=PAPER_BINS,
    )


def test_controller_round_trips_through_its_export(tmp_path, controller, reactor):
    export_controller(controller, tmp_path / "ctl", output_names=["x2"], dt=0.02)
    loaded = load_controller(tmp_path / "ctl")
    windows = np.random.default_rng(1).uniform(0, 0.2, size=(200, 4))
    np.testing.assert_array_equal(loaded(windows), controller(windows))
    draws = draw_scenarios(reactor, 0, range(4))
    a = simulate_closed_loop(reactor, controller, draws.x0, draws.w, M=3, horizon=40)
    b = simulate_closed_loop(reactor, loaded, draws.x0, draws.w, M=3, horizon=40)
    np.testing.assert_array_equal(a.u, b.u)


def test_runtime_feedback_matches_the_batch_simulation(controller, reactor):
    draws = draw_scenarios(reactor, 0, range(1))
    batch = simulate_closed_loop(reactor, controller, draws.x0, draws.w, M=3, horizon=30)
    runtime = OutputFeedback(controller)
    applied = [runtime.step(batch.y[0, k]) for k in range(30)]
    np.testing.assert_array_equal(np.array(applied), batch.u[0])


@pytest.mark.parametrize("function", [eval, operator.neg])
def test_foreign_types_are_refused(tmp_path, controller, function):
    """An estimator smuggling a function reference (here eval) is not loaded."""
    export_controller(controller, tmp_path / "ctl", output_names=["x2"], dt=0.02)
    skops.io.dump(FunctionTransformer(func=function), tmp_path / "ctl" / "model.skops")
    seal_directory(tmp_path / "ctl")  # whoever swaps the file can rewrite the manifest too
    with pytest.raises(ValueError, match="FunctionTransformer.*not types the exporter writes"):
        load_controller(tmp_path / "ctl")


def test_past_input_controller_sees_its_inputs_in_closed_loop_and_at_runtime(reactor, tmp_path):
    rng = np.random.default_rng(2)
    M = 3
    features = rng.uniform(0, 0.45, size=(600, 2 * M + 1))
    u = np.where(features[:, M + 1] > 0.25, 0.449, 0.049)  # "repeat the last input"
    controller = fit_controller(
        features,
        PAPER_BINS.classify(u),
        np.repeat(np.arange(60), 10),
        M=M,
        input_lower=(0.049,),
        input_upper=(0.449,),
        bins=PAPER_BINS,
        learner="rf_classifier_past_inputs",
    )
    assert controller.past_inputs
    seen = []

    def spy(batch_features):
        seen.append(batch_features.copy())
        return controller(batch_features)

    draws = draw_scenarios(reactor, 0, range(2))
    batch = simulate_closed_loop(reactor, spy, draws.x0, draws.w, M=M, horizon=12, past_inputs=True)
    for k in range(M, 12):  # the previous inputs are the applied ones, newest first
        np.testing.assert_array_equal(seen[k][:, M + 1 :], batch.u[:, k - M : k, 0][:, ::-1])
    export_controller(controller, tmp_path / "ctl", output_names=["x2"], dt=0.02)
    runtime = OutputFeedback(load_controller(tmp_path / "ctl"))
    np.testing.assert_array_equal([runtime.step(batch.y[0, k]) for k in range(12)], batch.u[0])
