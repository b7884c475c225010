import math

import numpy as np
import pytest

from closed_loop.metrics import (
    closed_loop_metrics,
    compare_controllers,
    comparison_table,
    controller_rows,
    controller_rows_markdown,
    gap_to_ideal,
    paper_reading,
    recovered_advantage,
)


def test_gap_to_ideal_counts_ties_and_scenarios_that_beat_the_ideal():
    j_star = np.array([-10.0, -20.0, -40.0])
    j = np.array([-9.0, -20.0 * (1 - 1e-9), -40.4])  # 10 % worse, a tie, 1 % better
    gap = gap_to_ideal(j, j_star)
    assert gap.mean == pytest.approx((0.1 + 1e-9 - 0.01) / 3)
    assert gap.median == pytest.approx(1e-9)
    assert (gap.ties, gap.beats_ideal, gap.n_scenarios) == (1, 1, 3)
    assert gap.ci[0] <= gap.mean <= gap.ci[1]


def test_the_interval_collapses_when_every_scenario_has_the_same_gap():
    gap = gap_to_ideal([-9.0, -18.0, -27.0], [-10.0, -20.0, -30.0])
    assert gap.ci == pytest.approx((0.1, 0.1))


def test_recovered_advantage_with_a_scenario_of_zero_ideal_gain():
    j_star = np.array([-10.0, -20.0])
    baseline = np.array([-8.0, -20.0])  # ties with J* in scenario 2: nothing to recover there
    j = np.array([-9.0, -20.0])
    a = recovered_advantage(j, baseline, j_star, baseline="replay")
    assert a.ratio_of_means == pytest.approx(0.5)  # (-14 + 14.5) / (-14 + 15)
    assert a.difference == pytest.approx(0.5)
    assert a.median_per_scenario == pytest.approx(0.5)  # scenario 1 only
    assert a.zero_ideal_gain == 1 and a.better_than_baseline == 1


def test_no_advantage_to_recover_gives_nan_not_a_huge_number():
    j_star = np.array([-10.0, -20.0])
    a = recovered_advantage([-9.0, -19.0], j_star.copy(), j_star)
    assert math.isnan(a.ratio_of_means) and math.isnan(a.median_per_scenario)
    assert a.zero_ideal_gain == 2 and a.difference == pytest.approx(-1.0)


def test_a_near_zero_nominal_cost_is_never_reported_without_saying_so():
    j_star = np.array([-10.0, -10.0, -10.0])
    nominal = np.array([-0.05, -8.0, -8.0])  # within 1 % of zero in scenario 1
    learned = np.array([-5.0, -9.0, -9.0])
    reading = paper_reading(learned, nominal, j_star, baseline="nominal")
    assert reading.near_zero_baseline == 1
    assert reading.gain_ideal > 60  # the 'ideal gain' of thousands of percent the issue saw
    assert "CAUTION" in reading.text() and "within 1 % of zero" in reading.text()
    # The ratio of means reads the same data soberly: (−7.35 + 7.667) / (−7.35 + 10).
    a = recovered_advantage(learned, nominal, j_star)
    assert a.ratio_of_means == pytest.approx((learned.mean() - nominal.mean()) / (j_star.mean() - nominal.mean()))
    clean = paper_reading(learned[1:], nominal[1:], j_star[1:], baseline="nominal")
    assert clean.near_zero_baseline == 0 and "CAUTION" not in clean.text()
    assert clean.value == pytest.approx(0.5)


def test_compare_controllers_builds_one_table_with_every_baseline():
    rng = np.random.default_rng(0)
    j_star = -40 + rng.normal(0, 2, 30)
    costs = {
        "replay": j_star + 4 + rng.normal(0, 1, 30),
        "learned": j_star + 5 + rng.normal(0, 1, 30),
        "nominal": j_star * 0 + 0.1,
    }
    result = compare_controllers(costs, j_star, baselines=["replay", "nominal"], n_bootstrap=300)
    assert set(result["learned"].advantages) == {"replay", "nominal"}
    assert set(result["replay"].advantages) == {"nominal"}
    learned = result["learned"].advantages["replay"]
    assert learned.ci[0] <= learned.ratio_of_means <= learned.ci[1]
    assert learned.ratio_of_means < 0  # worse than the replay on average, by construction
    table = comparison_table(
        result,
        j_star,
        headline="replay",
        knows={"replay": "outputs + x0", "learned": "outputs only"},
        step_times={"learned": {"median_s": 2e-5, "p99_s": 1e-4, "mean_s": 3e-5}},
    )
    assert "| learned | outputs only |" in table and "20 µs / 100 µs / 30 µs" in table
    assert "(baseline)" in table.splitlines()[3]  # the replay row
    assert "CAUTION" in table  # the 'nominal' costs are all near zero


def test_the_report_table_is_its_rows_rendered():
    rng = np.random.default_rng(4)
    j_star = -40 + rng.normal(0, 2, 20)
    costs = {"replay": j_star + 4 + rng.normal(0, 1, 20), "learned": j_star + 2 + rng.normal(0, 1, 20)}
    result = compare_controllers(costs, j_star, baselines=["replay"], n_bootstrap=200)
    steps = {"learned": {"median_s": 2e-5, "p99_s": 1e-4, "mean_s": 3e-5}}
    rows = controller_rows(result, headline="replay", knows={"learned": "outputs only"}, step_times=steps)
    learned = rows[1]
    assert learned["gap"] == result["learned"].gap.mean and learned["ties"] == result["learned"].gap.ties
    assert learned["vs_headline"]["value"] == result["learned"].advantages["replay"].ratio_of_means
    assert rows[0]["vs_headline"] is None and rows[0]["median_s"] is None and learned["vs_paper"] is None
    table = comparison_table(result, j_star, headline="replay", knows={"learned": "outputs only"}, step_times=steps)
    assert controller_rows_markdown(rows, j_star_mean=float(j_star.mean()), headline="replay") == table
    # The renderer formats the rows, nothing else: an edited row is what it shows.
    learned.update(gap=0.1234, gap_low=0.1, gap_high=0.2)
    edited = controller_rows_markdown(rows, j_star_mean=float(j_star.mean()), headline="replay")
    assert "| 12.34% [10.00%, 20.00%] |" in edited.splitlines()[4]


def test_bad_costs_are_rejected_naming_the_field():
    with pytest.raises(ValueError, match="J of replay: 2 costs, expected 3"):
        recovered_advantage([1.0, 2.0, 3.0], [1.0, 2.0], [1.0, 2.0, 3.0], baseline="replay")
    with pytest.raises(ValueError, match="baselines: \\['x'\\]"):
        compare_controllers({"a": [1.0]}, [1.0], baselines=["x"])
    with pytest.raises(ValueError, match="must be finite"):
        gap_to_ideal([np.nan], [1.0])


def test_closed_loop_metrics_on_a_hand_made_case():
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
    metrics = closed_loop_metrics(j_ideal, j_nominal, j_learned, n_bootstrap=50)
    assert metrics.recovered_advantage == pytest.approx(0.1 / 1.1)
    assert metrics.recovered_ratio_of_means == pytest.approx(1.0 / 11.0)
    assert metrics.recovered_median_per_scenario == pytest.approx(0.5)  # ratios 1 and 0


def test_beating_the_ideal_is_counted_with_a_tolerance():
    j_ideal = np.array([-10.0, -10.0, -10.0])
    j_nominal = np.array([-8.0, -8.0, -8.0])
    j_learned = np.array([-10.0 - 1e-9, -10.5, -9.0])
    metrics = closed_loop_metrics(j_ideal, j_nominal, j_learned, n_bootstrap=50)
    assert metrics.learned_beats_ideal == 1


def test_mismatched_lengths_are_rejected():
    with pytest.raises(ValueError, match="costs: J_ideal, J_nominal and J_learned must be equal-length"):
        closed_loop_metrics([1.0, 2.0], [1.0], [1.0, 2.0])
