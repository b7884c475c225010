"""A bad reading never poisons the loop (issue 28, item 2): every runtime controller
checks y, holds (counting it) or raises in one line, and the reading never enters the
window or the filter."""

from __future__ import annotations

import numpy as np
import pytest

from closed_loop.estimation import KalmanSettings
from learning.export import MeasurementError, OutputFeedback, export_controller, load_controller
from learning.learners import PolicyDesign, fit_policy
from tests.learning.conftest import tiny_reactor_controller

BAD_READINGS = [float("nan"), None, float("inf"), -1e300, "0.5", [0.1, 0.2], np.array(["a"]), object()]
GOOD = np.random.default_rng(5).uniform(0, 0.2, size=16)


def _inputs(runtime: OutputFeedback, readings) -> list[np.ndarray]:
    runtime.reset()
    return [runtime.step(y) for y in readings]


@pytest.mark.parametrize("bad", BAD_READINGS, ids=repr)
def test_a_window_controller_holds_its_input_and_the_window_stays_clean(exported_reactor, bad):
    runtime = OutputFeedback(load_controller(exported_reactor))
    j = 6
    faulty = [*GOOD[:j], bad, *GOOD[j + 1 :]]
    stood_in = [*GOOD[:j], GOOD[j - 1], *GOOD[j + 1 :]]  # the last good reading in its place
    held = _inputs(runtime, faulty)
    assert runtime.bad_readings == 1
    clean = _inputs(runtime, stood_in)
    np.testing.assert_array_equal(held[j], held[j - 1])  # the input is held
    np.testing.assert_array_equal(held[j + 1 :], clean[j + 1 :])  # and the next M steps are as without the fault
    assert all(np.isfinite(u).all() and 0.049 <= u[0] <= 0.449 for u in held)


def test_the_raise_policy_is_one_line_and_leaves_the_state_as_it_was(tmp_path):
    directory = export_controller(
        tiny_reactor_controller(), tmp_path / "ctl", output_names=["x2"], dt=0.02, measurement_policy="raise"
    )
    runtime = OutputFeedback(load_controller(directory))
    reference = _inputs(runtime, GOOD)
    runtime.reset()
    applied = [runtime.step(y) for y in GOOD[:5]]
    for bad in BAD_READINGS:
        with pytest.raises(
            MeasurementError, match=r"^y: step 5 read .*, not 1 finite number\(s\) \(policy: raise\)$"
        ) as e:
            runtime.step(bad)
        assert "\n" not in str(e.value)
    applied += [runtime.step(y) for y in GOOD[5:]]
    np.testing.assert_array_equal(applied, reference)
    assert runtime.bad_readings == 0


def test_before_any_good_reading_the_controller_waits_at_the_middle_of_u(exported_reactor):
    runtime = OutputFeedback(load_controller(exported_reactor))
    np.testing.assert_array_equal(runtime.step(None), [0.5 * (0.049 + 0.449)])
    after = [runtime.step(y) for y in GOOD]
    np.testing.assert_array_equal(after, _inputs(runtime, GOOD))  # its clock starts at the first good reading


def test_an_export_with_an_unknown_policy_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"measurement_policy: must be one of hold, raise, got 'skip'"):
        export_controller(
            tiny_reactor_controller(), tmp_path / "c", output_names=["x2"], dt=0.02, measurement_policy="skip"
        )


def test_an_estimator_controller_never_feeds_a_bad_reading_to_its_filter(van_der_pol, tmp_path):
    rng = np.random.default_rng(0)
    features = rng.uniform(-1, 1, size=(200, van_der_pol.n_x + van_der_pol.n_w + 1))
    controller = fit_policy(
        features,
        features[:, :1] / 2,
        design=PolicyDesign(kalman=KalmanSettings(sigma_y=0.05), trees=3, leaves=8),
        model_name="van_der_pol",
        input_lower=van_der_pol.input_lower,
        input_upper=van_der_pol.input_upper,
        n_jobs=1,
    )
    loaded = load_controller(export_controller(controller, tmp_path / "ctl", output_names=["position"], dt=0.1))
    readings = np.sin(np.arange(12) / 3.0)
    runtime = OutputFeedback(loaded)
    j = 4
    runs = []
    for bad in (float("nan"), None, 1e300, -np.inf):  # what a bad reading holds never reaches the filter
        runs.append(_inputs(runtime, [*readings[:j], bad, *readings[j + 1 :]]))
        assert runtime.bad_readings == 1
        np.testing.assert_array_equal(runs[-1][j], runs[-1][j - 1])
        estimate = runtime._online.filter.z.copy()
        assert np.isfinite(estimate).all()
    for run in runs[1:]:
        np.testing.assert_array_equal(run, runs[0])
    assert np.isfinite(runs[0]).all()
    _inputs(runtime, readings)
    assert not np.array_equal(estimate, runtime._online.filter.z)  # the fault was seen: the filter took a stand-in
    with pytest.raises(MeasurementError, match="policy: raise"):
        OutputFeedback(loaded, measurement_policy="raise").step([1.0, 2.0])
