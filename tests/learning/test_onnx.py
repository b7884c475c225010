"""The policy as ONNX (skl2onnx, onnxruntime) against sklearn's, on whole closed loops."""

import numpy as np
import pytest

from closed_loop.bounded_restart import BoundedRestart
from closed_loop.controllers import simulate_controllers
from learning.native import PythonRuntime, SteppedController
from learning.onnx_export import ONNX_INPUT_TOLERANCE, OnnxPolicy, export_onnx
from plants.sampling import draw_scenarios
from tests.learning.policies import HORIZON, synthetic_policy

RESTART = BoundedRestart(evaluations=6)


@pytest.mark.slow  # two closed-loop runtimes, each compiling the filter's functions once
def test_the_onnx_policy_steps_whole_closed_loops_as_sklearns(reactor, tmp_path):
    """Same filter, the policy through onnxruntime or through sklearn's trees: the inputs
    agree to ONNX's float32 (ONNX_INPUT_TOLERANCE = 1e-6 absolute; U is 0.049..0.449)."""
    controller = synthetic_policy(reactor, trees=20)
    digest = export_onnx(controller, tmp_path / "policy.onnx")
    draws = draw_scenarios(reactor, 12, range(3))
    batch = len(draws.x0)

    def runtimes(policy):
        return [PythonRuntime(controller, RESTART, horizon=HORIZON, policy=policy) for _ in range(batch)]

    onnx = OnnxPolicy(tmp_path / "policy.onnx", digest, controller.input_lower, controller.input_upper)
    runs = simulate_controllers(
        reactor,
        [SteppedController("onnx", runtimes(onnx)), SteppedController("sklearn", runtimes(None))],
        draws.x0,
        draws.w,
        horizon=HORIZON,
    )
    u_onnx, u_sklearn = runs["onnx"].u, runs["sklearn"].u
    assert np.unique(u_sklearn).size > 20
    np.testing.assert_allclose(u_onnx, u_sklearn, rtol=0, atol=ONNX_INPUT_TOLERANCE)
    assert not np.array_equal(u_onnx, u_sklearn)  # float32 sums: the tolerance is needed, not slack


def test_the_onnx_policy_predicts_sklearns_inputs_on_many_features(reactor, tmp_path):
    controller = synthetic_policy(reactor, trees=20)
    digest = export_onnx(controller, tmp_path / "policy.onnx")
    features = np.random.default_rng(5).normal(size=(500, 7)) * [0.05, 0.05, 0.1, 0.3, 0.3, 0.3, 10] + [
        0.25,
        0.1,
        0.12,
        0,
        0,
        0,
        20,
    ]
    onnx = OnnxPolicy(tmp_path / "policy.onnx", digest, controller.input_lower, controller.input_upper)
    np.testing.assert_allclose(onnx(features), controller(features), rtol=0, atol=ONNX_INPUT_TOLERANCE)


def test_a_policy_that_is_no_forest_regressor_is_refused(reactor, tmp_path):
    from dataclasses import replace

    from sklearn.linear_model import LinearRegression

    controller = replace(synthetic_policy(reactor), estimator=LinearRegression())
    with pytest.raises(ValueError, match="policy: the ONNX export takes a RandomForestRegressor"):
        export_onnx(controller, tmp_path / "policy.onnx")
