"""The aggregate report on a hand-made results set: its rows, its Markdown and its figure
(drawn by figures.static, saved as PNG by the task)."""

import json

import numpy as np
import pytest
import xarray as xr
from matplotlib.figure import Figure

from figures.static import aggregation_gap
from tasks.aggregate_report import gap_figure, pooled_rounds, report_markdown


@pytest.fixture
def results():
    rng = np.random.default_rng(0)
    n, rounds, seeds = 12, 3, 2
    ideal = -40 + rng.normal(0, 1, n)
    # Round r's cost: a gap to J* of 10 %, 8 %, 6 %; the replay at 12 %.
    cost = np.stack([np.stack([ideal * (1 - g) for _ in range(seeds)]) for g in (0.10, 0.08, 0.06)])
    per_round = (("round", "seed"), np.ones((rounds, seeds)))
    ds = xr.Dataset(
        {
            "cost": (("round", "seed", "scenario"), cost),
            "ideal_cost": ("scenario", ideal),
            "replay_cost": ("scenario", ideal * (1 - 0.12)),
            "samples": per_round,
            "relabel_solves": per_round,
            "relabel_solve_seconds": per_round,
            "relabel_failed": per_round,
            "fit_seconds": per_round,
        },
        coords={"round": np.arange(rounds), "seed": np.arange(seeds), "scenario": np.arange(n)},
    )
    ds.attrs["config"] = json.dumps({"learner": "rf_classifier", "M": 10, "m": 200, "cloud_size": 5})
    ds.attrs["switch_times"] = json.dumps([10, 20])
    return ds


def test_the_rows_read_the_gap_and_the_advantage_over_the_replay(results):
    rows = pooled_rounds(results)
    assert [row["round"] for row in rows] == [0, 1, 2]
    assert [row["gap"] for row in rows] == pytest.approx([0.10, 0.08, 0.06])
    assert rows[0]["replay_gap"] == pytest.approx(0.12)
    assert rows[2]["gap_vs_round0"] == pytest.approx(0.6)
    # (J_replay - J) / (J_replay - J*) = (0.12 - 0.06) / 0.12 on every scenario.
    assert rows[2]["advantage_over_replay"] == pytest.approx(0.5)


def test_the_figure_is_drawn_in_figures_and_saved_by_the_task(results, tmp_path):
    rows = pooled_rounds(results)
    figure = aggregation_gap(rows)
    assert isinstance(figure, Figure)
    (axis,) = figure.axes
    np.testing.assert_allclose(axis.lines[0].get_ydata(), [10.0, 8.0, 6.0])
    name = gap_figure(rows, tmp_path / "gap.png")
    assert name == "gap.png" and (tmp_path / "gap.png").read_bytes().startswith(b"\x89PNG")
    markdown = report_markdown(results, rows, name)
    assert "![gap to J* against the round](gap.png)" in markdown
    assert "its mean gap to J* is 0.60 times round 0's (not halved)." in markdown
