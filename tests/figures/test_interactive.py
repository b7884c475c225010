"""figures/interactive.py imports and draws (a smoke test: the reporting layer is being
reshaped; each figure's content is tested through the dashboard's views)."""

import numpy as np
from bokeh.embed import json_item

from figures import interactive


def _renders(plot) -> dict:
    """The figure as the browser gets it: Bokeh serializes every model it holds."""
    return json_item(plot)


def test_the_scatter_draws_every_scenario_with_its_status():
    table = {
        "scenario": np.arange(4),
        "status": np.array([1, 1, 2, 3]),
        "cost": np.array([1.0, 2.0, 3.0, np.nan]),
        "x0:x1": np.array([0.1, 0.2, 0.3, 0.4]),
        "w:mu": np.array([1.0, 1.1, 0.9, 1.2]),
    }
    plot, source = interactive.parameter_scatter(
        table, {1: "solved", 2: "solved_on_fallback", 3: "failed"}, "x0:x1", "w:mu"
    )
    assert source.data["scenario"] == [0, 1, 2, 3]
    assert source.data["status"] == ["solved", "solved", "solved_on_fallback", "failed"]
    assert _renders(plot)["doc"]["roots"]


def test_the_controller_figures_draw():
    scenarios = np.array([3, 5, 8])
    costs = {"ideal replay": np.array([1.0, 2.0, 3.0]), "learned": np.array([1.1, 2.2, 3.1])}
    assert _renders(interactive.controller_costs_figure(costs, scenarios))["doc"]["roots"]
    plot, source = interactive.scenario_gaps_figure({"learned": np.array([0.1, 0.1, 0.03])}, scenarios, selected=5)
    assert sorted(set(source.data["scenario"])) == [3, 5, 8]
    assert _renders(plot)["doc"]["roots"]
