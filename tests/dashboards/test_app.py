"""Numbers behind the dashboard's views, on a 6-scenario store with one chunk of 3 solved."""

import shutil

import numpy as np
import pytest
import xarray as xr

from dashboards import app
from flows.deploy_settings import STORE_ROOT_ENV
from tasks.solving import solve_chunk

from .conftest import make_half_solved_store


@pytest.fixture(scope="module")
def ds(half_solved):
    _root, store = half_solved
    return store.dataset()


# --------------------------------------------------------------------------- stores


def test_store_root_prefers_argument_then_environment_then_runs(monkeypatch):
    monkeypatch.delenv(STORE_ROOT_ENV, raising=False)
    assert app.store_root() == "runs/"
    monkeypatch.setenv(STORE_ROOT_ENV, "/data/stores")
    assert app.store_root() == "/data/stores"
    assert app.store_root("/elsewhere") == "/elsewhere"


def test_list_stores_lists_zarr_directories_only(tmp_path):
    (tmp_path / "b.zarr").mkdir()
    (tmp_path / "a.zarr").mkdir()
    (tmp_path / "notes.zarr").write_text("a file, not a store")
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "nested.zarr").mkdir()
    assert app.list_stores(str(tmp_path)) == ["a.zarr", "b.zarr"]
    assert app.list_stores(str(tmp_path / "missing")) == []
    assert app.store_url(str(tmp_path) + "/", "a.zarr") == f"{tmp_path}/a.zarr"
    assert app.campaign_name("runs/demo.zarr") == "demo"


# --------------------------------------------------------------------------- numbers


def test_status_counts_and_solved_fraction(half_solved, ds):
    _root, store = half_solved
    counts = app.status_counts(ds)
    assert counts == {"pending": 3, "solved": 3, "solved_on_fallback": 0, "failed": 0}
    assert counts == store.counts()
    assert app.solved_fraction(counts) == pytest.approx(0.5)
    assert app.progress_text(counts) == "**3 / 6 solved (50 %)**"
    table = app.status_markdown(counts)
    assert "| pending | 3 |" in table and "| solved | 3 |" in table and "**6**" in table


def test_status_counts_decode_the_cf_flags_not_fixed_codes():
    ds = xr.Dataset({"status": ("scenario", np.array([5, 5, 0, 7], dtype=np.int8))})
    ds["status"].attrs.update(flag_values=[0, 5], flag_meanings="waiting done")
    assert app.status_counts(ds) == {"waiting": 1, "done": 2, "unknown": 1}
    assert app.solved_fraction({"solved": 1, "solved_on_fallback": 1, "failed": 2}) == 0.5
    assert app.solved_fraction({}) == 0.0


def test_campaign_config_is_the_stored_spec(ds):
    config = app.campaign_config(ds)
    assert config["model"] == "van_der_pol"
    assert config["n_scenarios"] == 6 and config["seed"] == 0 and config["horizon"] == 20
    assert '"n_scenarios": 6' in app.config_markdown(ds)


def test_solve_time_ecdf_and_quantiles_use_attempted_scenarios_only(ds):
    stored = ds["solve_time"].values
    assert np.isnan(stored[3:]).all(), "pending scenarios carry no solve time"
    expected = np.sort(stored[:3])
    times, fraction = app.solve_time_ecdf(ds)
    np.testing.assert_array_equal(times, expected)
    np.testing.assert_allclose(fraction, [1 / 3, 2 / 3, 1.0])
    q = app.solve_time_quantiles(ds, (0.5, 1.0))
    assert q[0.5] == pytest.approx(np.median(expected))
    assert q[1.0] == pytest.approx(expected.max())
    # The figure draws exactly these steps, from (0, 0).
    line = app.solve_time_figure(ds).axes[0].lines[0]
    np.testing.assert_array_equal(line.get_xdata()[1:], expected)
    np.testing.assert_allclose(line.get_ydata()[1:], fraction)


def test_input_samples_are_the_finite_inputs_of_solved_scenarios(ds):
    samples = app.input_samples(ds)
    assert list(samples) == ["force"]
    values = samples["force"]
    assert values.size == 3 * 20, "3 solved scenarios x N = 20 held inputs (last time is NaN)"
    np.testing.assert_array_equal(np.sort(values), np.sort(ds["u"].values[:3, :20, 0].ravel()))
    assert values.min() >= -1.0 - 1e-9 and values.max() <= 1.0 + 1e-9
    assert app.input_samples(ds, max_scenarios=1)["force"].size == 20
    counts = [p.get_height() for p in app.input_figure(ds).axes[0].patches]
    assert sum(counts) == 60


def test_parameter_ratios_divide_by_the_models_nominal_parameters():
    from control.model import get_model

    reactor = get_model("parallel_reactor")
    factors = np.array([[1.1, 0.9, 1.0], [0.5, 2.0, 1.25]])
    ds = xr.Dataset(
        {"w": (("scenario", "param"), factors * np.asarray(reactor.w_nominal))},
        coords={"scenario": [0, 1], "param": list(reactor.param_names)},
        attrs={"model": "parallel_reactor"},
    )
    ratios = app.parameter_ratios(ds)
    np.testing.assert_allclose(ratios.values, factors, rtol=1e-12)
    summary = app.ratio_summary(ratios)
    assert list(summary) == list(reactor.param_names)
    assert summary[reactor.param_names[1]]["max"] == pytest.approx(2.0)
    assert summary[reactor.param_names[0]]["mean"] == pytest.approx(0.8)


def test_ratio_summary_on_the_store(ds):
    ratios = app.parameter_ratios(ds)
    w = ds["w"].values[:, 0]  # van der Pol: one parameter, mu, nominal 1.0
    np.testing.assert_allclose(ratios.values[:, 0], w / 1.0)
    s = app.ratio_summary(ratios)["mu"]
    assert s["mean"] == pytest.approx(w.mean())
    assert s["std"] == pytest.approx(w.std())
    assert (s["min"], s["max"]) == (pytest.approx(w.min()), pytest.approx(w.max()))
    assert s["median"] == pytest.approx(np.median(w))
    assert "| mu |" in app.ratio_markdown(ratios)


def test_trajectory_plot_draws_the_first_solved_scenarios(ds):
    np.testing.assert_array_equal(app.trajectory_scenarios(ds), [0, 1, 2])
    np.testing.assert_array_equal(app.trajectory_scenarios(ds, 2), [0, 1])
    fig = app.trajectory_figure(ds)
    y_axis, u_axis = fig.axes
    assert len(y_axis.lines) == 3 and len(u_axis.lines) == 3
    np.testing.assert_array_equal(y_axis.lines[1].get_ydata(), ds["y"].values[1, :, 0])


# --------------------------------------------------------------------------- app


def test_dashboard_refreshes_when_the_store_changes(tmp_path, half_solved):
    root, store = half_solved
    shutil.copytree(store.url, tmp_path / "vdp_copy.zarr")
    board = app.CampaignDashboard(str(tmp_path), refresh_period_ms=0)
    assert board.selector.options == ["vdp_copy.zarr"]
    assert "Campaign vdp_copy" in board.title.object
    assert board.progress.value == 50
    assert "| pending | 3 |" in board.counts.object
    assert board.refresh() is False, "nothing changed: no re-render"

    solve_chunk(str(tmp_path / "vdp_copy.zarr"), 1)
    assert board.refresh() is True
    assert board.progress.value == 100
    assert "| pending | 0 |" in board.counts.object and "| solved | 6 |" in board.counts.object

    make_half_solved_store(tmp_path / "another.zarr")
    assert board.refresh() is True
    assert board.selector.options == ["another.zarr", "vdp_copy.zarr"]
    assert board.selector.value == "vdp_copy.zarr", "a new store keeps the selection"
    board.selector.value = "another.zarr"
    assert "Campaign another" in board.title.object and board.progress.value == 50


def test_dashboard_without_stores_says_so(tmp_path):
    board = app.CampaignDashboard(str(tmp_path / "empty"), refresh_period_ms=0)
    assert board.selector.options == []
    assert "No campaign store" in board.message.object
    assert board.views.visible is False


def test_dashboard_reports_an_unreadable_store(tmp_path):
    (tmp_path / "broken.zarr").mkdir()
    board = app.CampaignDashboard(str(tmp_path), refresh_period_ms=0)
    assert "Cannot read broken.zarr" in board.message.object
    assert board.views.visible is False
