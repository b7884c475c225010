import operator

import numpy as np
import pytest
import skops.io
from sklearn.preprocessing import FunctionTransformer

from control.closed_loop import simulate_closed_loop
from control.export import OutputFeedback, export_controller, load_controller
from control.labels import PAPER_BINS
from control.learning import fit_controller
from control.sampling import draw_scenarios


@pytest.fixture(scope="module")
def controller():
    rng = np.random.default_rng(0)
    windows = rng.uniform(0, 0.2, size=(400, 4))
    u = np.where(windows[:, 0] > windows[:, 3], 0.449, 0.049)
    return fit_controller(windows, PAPER_BINS.classify(u), np.repeat(np.arange(40), 10), M=3,
                          input_lower=(0.049,), input_upper=(0.449,), bins=PAPER_BINS)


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
    with pytest.raises(ValueError, match="refuses to load types outside scikit-learn/numpy"):
        load_controller(tmp_path / "ctl")
