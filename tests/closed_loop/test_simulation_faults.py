"""Dropouts and spikes in the readings (issue 28, item 2): drawn per (seed, scenario id),
run through an exported controller's runtime, the cost stated under a dropout rate."""

from __future__ import annotations

import numpy as np
import pytest

from closed_loop.simulation import (
    MeasurementFaults,
    measurement_faults,
    simulate_closed_loop,
    simulate_runtime_under_faults,
)
from learning.export import OutputFeedback, export_controller, load_controller
from plants.sampling import draw_scenarios
from tests.learning.conftest import tiny_reactor_controller


def test_faults_are_a_pure_function_of_seed_and_scenario_id():
    faults = MeasurementFaults(dropout_rate=0.1, spike_rate=0.05, spike_size=7.0)
    together = measurement_faults(faults, 3, [4, 9], 500, 2)
    alone = measurement_faults(faults, 3, [9], 500, 2)
    np.testing.assert_array_equal(together[1], alone[0])
    lost = np.isnan(together[:, :, 0])
    np.testing.assert_array_equal(lost, np.isnan(together[:, :, 1]))  # a dropout loses the whole reading
    assert 70 <= lost.sum() <= 130  # 1002 readings at 10 %
    spiked = np.abs(np.nan_to_num(together)) == 7.0
    assert 25 <= spiked[:, :, 0].sum() <= 75
    assert not np.array_equal(together, measurement_faults(faults, 4, [4, 9], 500, 2))


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"dropout_rate": 1.5}, r"dropout_rate: must be in \[0, 1\], got 1.5"),
        ({"spike_rate": float("nan")}, r"spike_rate: must be in \[0, 1\]"),
        ({"dropout_rate": 0.6, "spike_rate": 0.6}, r"dropout_rate \+ spike_rate: must be <= 1"),
        ({"spike_size": -1.0}, r"spike_size: must be finite and >= 0"),
    ],
)
def test_bad_fault_rates_are_refused_in_one_line(fields, match):
    with pytest.raises(ValueError, match=match):
        MeasurementFaults(**fields)


def test_an_exported_controller_under_dropouts_stays_in_bounds_and_states_its_cost(reactor, tmp_path):
    exported = export_controller(tiny_reactor_controller(), tmp_path / "ctl", output_names=["x2"], dt=0.02)
    controller = load_controller(exported)
    draws = draw_scenarios(reactor, 0, range(4))
    runtimes: list[OutputFeedback] = []

    def make_runtime():
        runtimes.append(OutputFeedback(controller))
        return runtimes[-1]

    clean = simulate_runtime_under_faults(
        reactor, make_runtime, draws.x0, draws.w, seed=0, scenario_ids=range(4), faults=MeasurementFaults(), horizon=30
    )
    batch = simulate_closed_loop(reactor, controller, draws.x0, draws.w, M=controller.M, horizon=30)
    np.testing.assert_array_equal(clean.u, batch.u)  # no fault: the runtime is the batch closed loop
    runtimes.clear()
    faults = MeasurementFaults(dropout_rate=0.2, spike_rate=0.05, spike_size=1e6)
    faulty = simulate_runtime_under_faults(
        reactor, make_runtime, draws.x0, draws.w, seed=0, scenario_ids=range(4), faults=faults, horizon=30
    )
    assert np.isfinite(faulty.cost).all() and np.isfinite(faulty.u).all()
    assert (faulty.u >= 0.049).all() and (faulty.u <= 0.449).all()
    lost = np.isnan(measurement_faults(faults, 0, range(4), 30, 1)[:, :30, 0])
    assert sum(r.bad_readings for r in runtimes) == np.count_nonzero(lost) > 0  # every dropout held, counted
    assert not np.array_equal(faulty.cost, clean.cost)  # a spike is a finite reading: it reaches the window


def test_every_batch_controller_under_dropouts_holds_its_input_and_never_sees_a_lost_reading(reactor):
    """The batch loop's hold policy: a controller that reads outputs applies its last input
    where the reading is lost and sees the last good reading instead; one that reads no
    output (a replay) is untouched; the first reading is taken good."""
    from closed_loop.controllers import OpenLoopReplay, WindowFeedback, simulate_controllers

    draws = draw_scenarios(reactor, 0, range(3))
    horizon = 40
    replayed = np.full((3, horizon, 1), 0.2)
    lower, upper = float(reactor.input_lower[0]), float(reactor.input_upper[0])

    def feedback(features):  # a reading-driven input: any NaN reaching it would show in u
        return np.clip(lower + 5.0 * features[:, :1], lower, upper)

    controllers = lambda: [OpenLoopReplay("replay", replayed), WindowFeedback("window", feedback, 1)]  # noqa: E731
    faults = measurement_faults(MeasurementFaults(dropout_rate=0.3), 7, range(3), horizon, reactor.n_y)
    clean = simulate_controllers(reactor, controllers(), draws.x0, draws.w, horizon=horizon)
    held = simulate_controllers(
        reactor, controllers(), draws.x0, draws.w, horizon=horizon, output_noise=faults, hold_lost_readings=True
    )
    lost = np.isnan(faults[:, :, 0])
    lost[:, 0] = False  # the first reading is taken good
    window = held["window"]
    assert np.isfinite(window.y).all() and np.isfinite(window.u).all() and np.isfinite(window.cost).all()
    steps = np.nonzero(lost[:, 1:horizon])
    rows, ks = steps[0], steps[1] + 1
    np.testing.assert_array_equal(window.u[rows, ks], window.u[rows, ks - 1])  # the input held
    np.testing.assert_array_equal(window.y[rows, ks], window.y[rows, ks - 1])  # the lost reading never seen
    np.testing.assert_array_equal(window.held_steps, lost[:, :horizon].sum(axis=1))
    assert window.held_steps.sum() > 0 and not np.array_equal(window.cost, clean["window"].cost)
    np.testing.assert_array_equal(held["replay"].u, clean["replay"].u)
    np.testing.assert_array_equal(held["replay"].cost, clean["replay"].cost)
    assert held["replay"].held_steps.sum() == 0
