import numpy as np
import pytest

from closed_loop.evaluation import closed_loop_metrics, recovered_advantage


def test_metrics_on_a_hand_made_case():
    # Two scenarios; nominal -10 and -20, ideal 20 % and 40 % better, learned half of that.
    j_nominal = np.array([-10.0, -20.0])
    j_ideal = np.array([-12.0, -28.0])
    j_learned = np.array([-11.0, -24.0])
    metrics = closed_loop_metrics(j_ideal, j_nominal, j_learned, n_bootstrap=200)
    assert metrics.gain_ideal == pytest.approx((0.2 + 0.4) / 2)
    assert metrics.gain_learned == pytest.approx((0.1 + 0.2) / 2)
    assert metrics.recovered_advantage == pytest.approx(0.5)
    assert metrics.recovered_ratio_of_means == pytest.approx((-15 + 17.5) / (-15 + 20))
    assert metrics.recovered_median_per_scenario == pytest.approx(0.5)
    assert metrics.learned_beats_ideal == 0 and metrics.nominal_beats_ideal == 0
    low, high = metrics.recovered_advantage_ci
    assert low == pytest.approx(0.5) and high == pytest.approx(0.5)  # both scenarios recover 50 %


def test_readings_differ_when_scenarios_differ():
    j_nominal = np.array([-10.0, -10.0])
    j_ideal = np.array([-11.0, -20.0])
    j_learned = np.array([-11.0, -10.0])  # recovers all of a small gain, none of a big one
    paper, ratio = recovered_advantage(j_ideal, j_nominal, j_learned)
    assert paper == pytest.approx(0.1 / 1.1)
    assert ratio == pytest.approx(1.0 / 11.0)


def test_beating_the_ideal_is_counted_with_a_tolerance():
    j_ideal = np.array([-10.0, -10.0, -10.0])
    j_nominal = np.array([-8.0, -8.0, -8.0])
    j_learned = np.array([-10.0 - 1e-9, -10.5, -9.0])
    metrics = closed_loop_metrics(j_ideal, j_nominal, j_learned, n_bootstrap=50)
    assert metrics.learned_beats_ideal == 1


def test_mismatched_lengths_are_rejected():
    with pytest.raises(ValueError, match="costs: J_ideal, J_nominal and J_learned must be equal-length"):
        closed_loop_metrics([1.0, 2.0], [1.0], [1.0, 2.0])
