"""The main job end to end on the small plant: campaigns, sweep, report, exported controllers."""

import json

import numpy as np
import pytest
import xarray as xr

from closed_loop.metrics import closed_loop_metrics
from closed_loop.simulation import simulate_closed_loop
from flows.reproduce import ReproduceConfig, reproduce
from learning.export import OutputFeedback, load_controller
from plants.model import get_model
from storage.baselines import open_baselines
from tasks import report as report_module


def test_reproduce_writes_the_report_figures_and_controllers(prefect_server, tmp_path):
    out = tmp_path / "repro"
    config = ReproduceConfig(
        scale="quick",
        out=str(out),
        model="van_der_pol",
        horizon=20,
        M=2,
        m_values=[4, 8],
        n_q=10,
        n_v=6,
        workers=2,
        baselines=True,
        baselines_every=5,
    )
    summary = reproduce(config)
    report = (out / "report.md").read_text()
    assert "| 4 |" in report and "| 8 |" in report
    for name in (
        "parameter_dispersion",
        "solve_time_cdf",
        "optimal_inputs",
        "confusion_matrices",
        "closed_loop",
        "controllers",
    ):
        png = out / "figures" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"figures/{name}.png" in report
    assert [row["m"] for row in summary["rows"]] == [4, 8]
    # The optional stage: every controller, the learned ones at the largest m, in one table.
    every = open_baselines(summary["baselines"])
    assert "## Every controller on the validation cloud" in report
    assert report_module.controllers_markdown(every) in report
    for name in every["controller"].values:
        assert f"| {name} | {every['knows'].sel(controller=name).item()} |" in report
    assert "learned + clock k (M=2, m=8)" in every["controller"].values
    stores = {name: xr.open_zarr(url) for name, url in summary["stores"].items()}
    assert stores["train"].sizes["scenario"] == 10 and stores["ideal"].sizes["scenario"] == 6
    np.testing.assert_array_equal(stores["ideal"]["x0"].values, stores["nominal"]["x0"].values)
    assert np.all(stores["nominal"]["w"].values == 1.0)  # van der Pol's nominal mu
    # The exported controller runs on "a plant": the runtime equals the batch closed loop.
    controller = load_controller(out / "controllers" / "m8")
    assert controller.model_name == "van_der_pol"  # it names its plant, checked against it on load
    plant = get_model("van_der_pol")
    ideal = stores["ideal"].load()
    batch = simulate_closed_loop(plant, controller, ideal["x0"].values[:1], ideal["w"].values[:1], M=2, horizon=20)
    runtime = OutputFeedback(controller)
    np.testing.assert_array_equal([runtime.step(batch.y[0, k]) for k in range(20)], batch.u[0])
    # The deployable controller: exported beside the paper's, in the report, among every controller,
    # and its exported runtime gives the inputs of the baselines stage's closed loop.
    assert "## The deployable output feedback" in report
    assert json.loads((out / "deployable.json").read_text())["directory"] == str(out / "controllers" / "deployable")
    assert "The deployable output feedback" in (out / "report.html").read_text()  # in the exported dashboard
    assert summary["deployable"]["directory"] == str(out / "controllers" / "deployable")
    deployable = load_controller(out / "controllers" / "deployable")
    assert deployable.feature_map.name == "estimate+clock" and deployable.model_name == "van_der_pol"
    assert "learned policy on a Kalman estimate" in every["controller"].values
    assert every["knows"].sel(controller="learned policy on a Kalman estimate").item() == "outputs only"
    stored = every.sel(controller="learned policy on a Kalman estimate")
    runtime = OutputFeedback(load_controller(out / "baselines" / "controllers" / "deployable"))
    scenario = stored.isel(validation_scenario=0)
    applied = [runtime.step(scenario["y"].values[k]) for k in range(20)]
    np.testing.assert_allclose(np.asarray(applied), scenario["u"].values[:20], rtol=0, atol=1e-12)

    # The report's numbers are the sweep's records, recomputed here from their costs.
    results = xr.open_zarr(summary["results"]).load()
    solved = int(np.isin(stores["train"]["status"].values, (1, 2)).sum())
    for row in summary["rows"]:
        cell = results.sel(M=2, m=row["m"], seed=0).isel(n_q=0, learner=0)
        np.testing.assert_allclose(cell["J_ideal"].values, ideal["cost"].values)  # J* of the ideal store
        expected = closed_loop_metrics(
            cell["J_ideal"].values, cell["J_nominal"].values, cell["J_learned"].values, seed=0
        )
        assert row["recovered_advantage"] == pytest.approx(expected.recovered_advantage)
        assert row["gain_ideal"] == pytest.approx(expected.gain_ideal)
        assert row["gain_learned"] == pytest.approx(expected.gain_learned)
        assert row["samples"] == solved * row["m"]
        assert (
            f"| {row['m']} | {row['samples']} | {expected.gain_ideal:.1%} | {expected.gain_learned:.1%} | "
            f"{expected.recovered_advantage:.1%} ["
        ) in report
    # The exported m = 8 controller is the forest whose closed-loop costs the report shows.
    whole = simulate_closed_loop(plant, controller, ideal["x0"].values, ideal["w"].values, M=2, horizon=20)
    np.testing.assert_allclose(whole.cost, results.sel(M=2, m=8, seed=0).isel(n_q=0, learner=0)["J_learned"].values)
