"""Numbers behind the dashboard's views (figures.data), and the views' reactions to their
widgets, on stores and sweep results made here (van der Pol, horizon 20)."""

import shutil
import tracemalloc

import numpy as np
import pytest
import xarray as xr

from dashboards import catalog
from dashboards.app import FactoryDashboard
from dashboards.views import CampaignView, ExplorerView, LearningView, TradeoffView
from figures import data, static
from storage.baselines import baselines_url, open_baselines
from storage.results import open_results
from storage.settings import STORE_ROOT_ENV
from tasks.solving import solve_chunk

from .conftest import GRID, make_half_solved_store


@pytest.fixture(scope="module")
def ds(half_solved):
    _root, store = half_solved
    return data.with_small_loaded(catalog.open_campaign(store.url))


def _sources(bokeh_model, name):
    return [m for m in bokeh_model.references() if getattr(m, "name", None) == name]


def _source(bokeh_model, name):
    (source,) = _sources(bokeh_model, name)
    return source.data


# --------------------------------------------------------------------------- catalog


def test_store_root_prefers_argument_then_environment_then_runs(monkeypatch):
    monkeypatch.delenv(STORE_ROOT_ENV, raising=False)
    assert catalog.store_root() == "runs/"
    monkeypatch.setenv(STORE_ROOT_ENV, "/data/stores")
    assert catalog.store_root() == "/data/stores"
    assert catalog.store_root("/elsewhere") == "/elsewhere"


def test_stores_and_results_are_found_three_levels_deep_without_entering_stores(tmp_path):
    (tmp_path / "b.zarr").mkdir()
    (tmp_path / "a.zarr" / "inner.zarr").mkdir(parents=True)  # inside a store: not listed
    (tmp_path / "notes.zarr").write_text("a file, not a store")
    (tmp_path / "run" / "stores" / "train.zarr").mkdir(parents=True)
    (tmp_path / "run" / "results" / "sweep.zarr").mkdir(parents=True)
    (tmp_path / "one" / "two" / "three" / "deep.zarr").mkdir(parents=True)  # 4 levels: too deep
    assert catalog.list_stores(str(tmp_path)) == ["a.zarr", "b.zarr", "run/stores/train.zarr"]
    assert catalog.list_results(str(tmp_path)) == ["run/results"]
    assert catalog.list_stores(str(tmp_path / "missing")) == []
    assert catalog.join(str(tmp_path) + "/", "a.zarr") == f"{tmp_path}/a.zarr"
    assert catalog.join(str(tmp_path), ".") == str(tmp_path)
    assert catalog.campaign_name("runs/demo.zarr") == "demo"


# --------------------------------------------------------------------------- campaign numbers


def test_status_counts_solved_fraction_and_chunks(half_solved, ds):
    _root, store = half_solved
    counts = data.status_counts(ds)
    assert counts == {"pending": 3, "solved": 3, "solved_on_fallback": 0, "failed": 0}
    assert counts == store.counts()
    assert data.solved_fraction(counts) == pytest.approx(0.5)
    assert data.chunk_progress(ds) == (1, 2)


def test_status_counts_decode_the_cf_flags_not_fixed_codes():
    flags = xr.Dataset({"status": ("scenario", np.array([5, 5, 0, 7], dtype=np.int8))})
    flags["status"].attrs.update(flag_values=[0, 5], flag_meanings="waiting done")
    assert data.status_counts(flags) == {"waiting": 1, "done": 2, "unknown": 1}
    assert data.solved_fraction({"solved": 1, "solved_on_fallback": 1, "failed": 2}) == 0.5
    assert data.solved_fraction({}) == 0.0


def test_solve_time_ecdf_and_quantiles_use_attempted_scenarios_only(ds):
    stored = ds["solve_time"].values
    assert np.isnan(stored[3:]).all(), "pending scenarios carry no solve time"
    expected = np.sort(stored[:3])
    times, fraction = data.solve_time_ecdf(ds)
    np.testing.assert_array_equal(times, expected)
    np.testing.assert_allclose(fraction, [1 / 3, 2 / 3, 1.0])
    q = data.solve_time_quantiles(ds, (0.5, 1.0))
    assert q[0.5] == pytest.approx(np.median(expected))
    assert q[1.0] == pytest.approx(expected.max())
    line = static.solve_time_cdf(ds).axes[0].lines[0]  # the figure draws exactly these steps
    np.testing.assert_array_equal(line.get_xdata(), expected)
    np.testing.assert_allclose(line.get_ydata(), fraction)


def test_input_samples_are_the_finite_inputs_of_solved_scenarios(ds):
    values = data.input_samples(ds)["force"]
    assert values.size == 3 * 20, "3 solved scenarios x N = 20 held inputs (last time is NaN)"
    np.testing.assert_array_equal(np.sort(values), np.sort(ds["u"].values[:3, :20, 0].ravel()))
    assert data.input_samples(ds, max_scenarios=1)["force"].size == 20
    counts = [p.get_height() for p in static.optimal_input_histogram(ds).axes[0].patches]
    assert sum(counts) == 60


def test_iterations_are_those_of_attempted_scenarios(ds):
    np.testing.assert_array_equal(data.iterations(ds), ds["iterations"].values[:3])
    counts = [p.get_height() for p in static.iteration_histogram(ds).axes[0].patches]
    assert sum(counts) == 3


def test_parameter_ratios_divide_by_the_models_nominal_parameters():
    from plants.model import get_model

    reactor = get_model("parallel_reactor")
    factors = np.array([[1.1, 0.9, 1.0], [0.5, 2.0, 1.25]])
    w = xr.Dataset(
        {"w": (("scenario", "param"), factors * np.asarray(reactor.w_nominal))},
        coords={"scenario": [0, 1], "param": list(reactor.param_names)},
        attrs={"model": "parallel_reactor"},
    )
    ratios = data.parameter_ratios(w)
    np.testing.assert_allclose(ratios.values, factors, rtol=1e-12)
    summary = data.ratio_summary(ratios)
    assert summary[reactor.param_names[1]]["max"] == pytest.approx(2.0)
    assert summary[reactor.param_names[0]]["mean"] == pytest.approx(0.8)


def test_trajectory_figure_draws_the_first_solved_scenarios(ds):
    np.testing.assert_array_equal(data.trajectory_scenarios(ds), [0, 1, 2])
    y_axis, u_axis = static.trajectories(ds).axes
    assert len(y_axis.lines) == 3 and len(u_axis.lines) == 3
    np.testing.assert_array_equal(y_axis.lines[1].get_ydata(), ds["y"].values[1, :, 0])


def test_harvested_samples_are_the_papers_window_and_refuse_what_does_not_fit():
    np.testing.assert_array_equal(data.harvested_samples(20, 4, 6), [4, 5, 6, 7, 8, 9])
    with pytest.raises(ValueError, match=r"M \+ m: must be <= N = 20"):
        data.harvested_samples(20, 15, 6)
    with pytest.raises(ValueError, match="m: must be an integer >= 1"):
        data.harvested_samples(20, 2, 0)


# --------------------------------------------------------------------------- results numbers


def test_sweep_numbers_equal_the_cell_records(factory_root):
    root, records = factory_root
    results = open_results(root / "results")
    assert data.grid(results)["M"] == list(GRID["M"]) and data.grid(results)["m"] == list(GRID["m"])
    assert data.controllers(results)[:3] == ["J_ideal", "J_nominal", "J_learned"]
    curve = data.curves(results, "recovered_advantage", GRID["n_q"], GRID["learner"])
    for record in records:
        i, j = GRID["M"].index(record["cell"]["M"]), GRID["m"].index(record["cell"]["m"])
        metrics = record["metrics"]
        assert curve["mean"][i, j] == pytest.approx(metrics["recovered_advantage"])  # one seed
        assert curve["low"][i, j] == pytest.approx(metrics["recovered_advantage_low"])
        assert curve["high"][i, j] == pytest.approx(metrics["recovered_advantage_high"])
        costs = data.controller_costs(results, record["cell"])
        np.testing.assert_allclose(costs["J_learned"], record["J_learned"])
        gaps = data.gaps_to_ideal(costs)
        ideal = np.asarray(record["J_ideal"])
        np.testing.assert_allclose(gaps["J_nominal"], (np.asarray(record["J_nominal"]) - ideal) / np.abs(ideal))
        assert data.record_of(records, record["cell"]) is record
        test = data.confusion(record, "by_scenario", "test")
        assert data.accuracy_of(test) == pytest.approx(metrics["test_accuracy"])
    accuracy = data.accuracies(results, GRID["M"][0], GRID["n_q"], GRID["learner"])
    first = [r for r in records if r["cell"]["M"] == GRID["M"][0]]
    np.testing.assert_allclose(
        accuracy["test_accuracy"]["mean"],
        [r["metrics"]["test_accuracy"] for r in sorted(first, key=lambda r: r["cell"]["m"])],
    )


# --------------------------------------------------------------------------- app and views


def test_dashboard_refreshes_when_the_store_changes(tmp_path, half_solved):
    _root, store = half_solved
    shutil.copytree(store.url, tmp_path / "vdp_copy.zarr")
    board = FactoryDashboard(str(tmp_path), refresh_period_ms=0)
    assert board.selector.options == ["vdp_copy.zarr"]
    assert "Campaign vdp_copy" in board.title.object
    assert board.campaign.progress.value == 50
    assert "1 / 2 chunks done" in board.campaign.progress_label.object
    assert "| pending | 3 |" in board.campaign.counts.object
    assert board.refresh() is False, "nothing changed: no re-render"

    solve_chunk(str(tmp_path / "vdp_copy.zarr"), 1)
    assert board.refresh() is True
    assert board.campaign.progress.value == 100
    assert "| pending | 0 |" in board.campaign.counts.object

    make_half_solved_store(tmp_path / "another.zarr")
    assert board.refresh() is True
    assert board.selector.options == ["another.zarr", "vdp_copy.zarr"]
    assert board.selector.value == "vdp_copy.zarr", "a new store keeps the selection"
    board.selector.value = "another.zarr"
    assert "Campaign another" in board.title.object and board.campaign.progress.value == 50
    assert "No sweep results" in board.learning.message.object


def test_dashboard_without_stores_says_so(tmp_path):
    board = FactoryDashboard(str(tmp_path / "empty"), refresh_period_ms=0)
    assert board.selector.options == []
    assert "No campaign store" in board.message.object
    assert board.views.visible is False


def test_dashboard_reports_an_unreadable_store(tmp_path):
    (tmp_path / "broken.zarr").mkdir()
    board = FactoryDashboard(str(tmp_path), refresh_period_ms=0)
    assert "`broken.zarr`: store: no campaign store at" in board.unusable.object
    assert board.selector.options == [] and "that can be shown" in board.message.object
    assert board.views.visible is False


def test_one_store_it_cannot_use_is_listed_with_its_reason_and_the_others_work(tmp_path, half_solved):
    """A first store naming a model this process lacks (never imported), one of a newer
    schema, and a good one: the bad two are listed with their reasons, the good one shows
    (before: the whole app failed with a raw ModelNotAvailable traceback)."""
    import json

    _root, store = half_solved
    for name in ("a_untrusted.zarr", "b_newer.zarr", "c_good.zarr"):
        shutil.copytree(store.url, tmp_path / name)

    def edit(name, change):
        metadata = tmp_path / name / "zarr.json"
        root = json.loads(metadata.read_text())
        change(root["attributes"])
        root.pop("consolidated_metadata", None)
        metadata.write_text(json.dumps(root))

    def untrusted(attrs):
        config = json.loads(attrs["campaign_config"])
        config["model"] = "evilmod:PLANT"
        attrs["campaign_config"] = json.dumps(config)

    edit("a_untrusted.zarr", untrusted)
    edit("b_newer.zarr", lambda attrs: attrs.update(schema_version=99))
    board = FactoryDashboard(str(tmp_path), refresh_period_ms=0)
    assert board.selector.options == ["c_good.zarr"] and "Campaign c_good" in board.title.object
    listed = board.unusable.object
    assert "`a_untrusted.zarr`:" in listed and "evilmod:PLANT" in listed and "Traceback" not in listed
    assert "`b_newer.zarr`: written with schema 99" in listed
    assert board.campaign.damage.object == "" and board.views.visible is True


def test_the_campaign_view_warns_of_damage_and_a_store_it_cannot_read_says_why(tmp_path, half_solved):
    import zarr

    _root, store = half_solved
    for name in ("a_truncated.zarr", "b_nan.zarr"):
        shutil.copytree(store.url, tmp_path / name)
    chunk = tmp_path / "a_truncated.zarr" / "cost" / "c" / "0"
    chunk.write_bytes(chunk.read_bytes()[:5])
    zarr.open_group(str(tmp_path / "b_nan.zarr"), mode="r+")["cost"][0] = np.nan  # a solved scenario's
    board = FactoryDashboard(str(tmp_path), refresh_period_ms=0)
    assert "Cannot read a_truncated.zarr" in board.message.object
    assert "unreadable chunk: cost, chunk 0 (scenarios 0..2)" in board.message.object
    board.selector.value = "b_nan.zarr"
    assert board.views.visible is True and "Campaign b_nan" in board.title.object
    warning = board.campaign.damage.object
    assert "this store is damaged" in warning and "non-finite solved data: cost of 1 solved scenarios" in warning


def test_explorer_draws_the_chosen_scenario_window_and_samples(factory_root):
    root, _records = factory_root
    ds = data.with_small_loaded(catalog.open_campaign(str(root / "stores" / "train.zarr")))
    view = ExplorerView()
    view.show(ds, "stores/train.zarr")
    # van der Pol's own M = 4 and its largest swept m (7, 14, ...) that fits a 20-step horizon
    assert view.scenario.value == 0 and (view.M.value, view.m.value) == (4, 14)
    y = _source(view.plots.object, "trajectory_y")
    np.testing.assert_array_equal(y["position"], ds["y"].values[0, :, 0])

    view.scenario.value = 3
    np.testing.assert_array_equal(_source(view.plots.object, "trajectory_y")["position"], ds["y"].values[3, :, 0])
    np.testing.assert_array_equal(_source(view.plots.object, "trajectory_x")["velocity"], ds["x"].values[3, :, 1])
    assert view.scatter_source.selected.indices == [3], "the scatter marks the chosen scenario"

    view.M.value, view.m.value = 2, 4
    harvested = _source(view.plots.object, "harvested_u")
    np.testing.assert_allclose(harvested["t"], ds["time"].values[2:6])
    np.testing.assert_array_equal(harvested["force"], ds["u"].values[3, 2:6, 0])
    (window,) = _sources(view.plots.object, "window_y")
    assert window.right == pytest.approx(ds["time"].values[2])
    assert "m = 4 samples at k = 2 ... 5" in view.caption.object

    view.scatter_source.selected.indices = [7]  # what a tap on the scatter does
    assert view.scenario.value == 7
    np.testing.assert_array_equal(_source(view.plots.object, "trajectory_y")["position"], ds["y"].values[7, :, 0])

    view.m.value = 19
    assert "M + m: must be <= N = 20" in view.problem.object


def test_learning_view_follows_the_chosen_cell(factory_root):
    root, records = factory_root
    results = open_results(root / "results")
    view = LearningView()
    view.show(results, data.load_records(root / "results"), "results")
    assert view.current_cell() == {"M": 2, "m": 6, "n_q": 12, "learner": "rf_classifier", "seed": 0}
    before = view.scores.object
    record = data.record_of(records, view.current_cell())
    assert f"| by scenario | test (validation campaign) | {100 * record['metrics']['test_accuracy']:.1f} % |" in before
    view.cell["m"].value = 3
    record = data.record_of(records, view.current_cell())
    assert view.scores.object != before
    assert (
        f"| by scenario | test (validation campaign) | {100 * record['metrics']['test_accuracy']:.1f} % |"
        in view.scores.object
    )
    titles = [axis.get_title() for axis in view.confusion.object.axes]
    assert any("test (validation campaign), by scenario" in t for t in titles)


def test_tradeoff_view_draws_the_grid_and_the_cell(factory_root):
    root, records = factory_root
    results = open_results(root / "results")
    view = TradeoffView()
    view.show(results, "results")
    assert view.variable.value == "recovered_ratio_of_means"
    heat = _source(view.heat.object, "heat_map")
    by_cell = {(str(r["cell"]["M"]), str(r["cell"]["m"])): r["metrics"] for r in records}
    for M, m, value in zip(heat["M"], heat["m"], heat["value"], strict=True):
        assert value == pytest.approx(by_cell[M, m]["recovered_ratio_of_means"])
    view.variable.value = "test_accuracy"
    heat = _source(view.heat.object, "heat_map")
    for M, m, value in zip(heat["M"], heat["m"], heat["value"], strict=True):
        assert value == pytest.approx(by_cell[M, m]["test_accuracy"])
    view.cell["M"].value, view.cell["m"].value = 4, 3
    record = data.record_of(records, view.current_cell())
    np.testing.assert_allclose(_source(view.costs.object, "costs_J_nominal")["cost"], record["J_nominal"])
    assert "M = 4, m = 3" in view.summary.object and "not recorded" in view.summary.object


def test_a_campaign_of_100000_scenarios_shows_without_reading_its_trajectories(tmp_path, half_solved):
    """Written through the store API (a template and two chunks); the campaign view and
    the explorer read its 1-D variables and a few scenarios, never x, u, y whole."""
    from optimal_control.campaign import CampaignSpec
    from storage import schema
    from storage.store import ChunkResults, TrajectoryStore

    n, size, horizon = 100_000, 2_000, 100
    store = TrajectoryStore.create(
        str(tmp_path / "big.zarr"),
        CampaignSpec(model="van_der_pol", n_scenarios=n, seed=0, horizon=horizon),
        chunk_size=size,
    )
    rng = np.random.default_rng(0)

    def chunk(status):
        return ChunkResults(
            x=rng.normal(size=(size, horizon + 1, 2)),
            u=rng.uniform(-1, 1, (size, horizon, 1)),
            y=rng.normal(size=(size, horizon + 1, 1)),
            cost=rng.uniform(1, 5, size),
            status=np.full(size, status, np.int8),
            iterations=rng.integers(5, 30, size).astype("i4"),
            solve_time=rng.uniform(1e-3, 1e-2, size),
            attempts=np.ones(size, "i1"),
            ipopt_status=np.full(size, 3, "i1"),
            start=np.zeros(size, "i1"),
            start_cost_spread=np.zeros(size),
        )

    store.write_chunk(0, chunk(schema.SOLVED))
    store.write_chunk(7, chunk(schema.FAILED))
    trajectory_bytes = n * (horizon + 1) * (2 + 1 + 1) * 8  # x, u, y as float64: 323 MB

    # Warm: imports and first renders allocate on their own.
    CampaignView().show(data.with_small_loaded(catalog.open_campaign(str(half_solved[1].url))), "small")
    tracemalloc.start()
    try:
        ds = data.with_small_loaded(catalog.open_campaign(store.url))
        campaign = CampaignView()
        campaign.show(ds, "big.zarr")
        explorer = ExplorerView()
        explorer.show(ds, "big.zarr")
        _current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < trajectory_bytes / 8, f"peak {peak / 1e6:.0f} MB: trajectories were read"
    assert "2000 / 100000 solved (2 %)" in campaign.progress_label.object
    assert "2 / 50 chunks done" in campaign.progress_label.object
    assert "| 14000 | Infeasible_Problem_Detected | 1 |" in campaign.failures.object
    assert "(first 20 of 2000)" in campaign.failures.object
    assert len(campaign.trajectory_plot.object.axes[0].lines) == 5
    assert len(explorer.scatter_source.data["scenario"]) == 20_000  # the scatter's cap
    assert not isinstance(ds["x"].variable._data, np.ndarray), "x stays lazy"


# --------------------------------------------------------------------------- controllers


def test_controllers_view_shows_every_controller_of_the_baselines_dataset(baselines_root):
    from closed_loop.baselines import IDEAL_REPLAY, REPLAY
    from closed_loop.metrics import compare_controllers
    from dashboards.views import ControllersView

    root, _records, url = baselines_root
    ds = xr.open_zarr(url).load()
    names = [str(n) for n in ds["controller"].values]
    view = ControllersView()
    view.show(open_baselines(baselines_url(root / "baselines")), "baselines")
    costs = {n: ds["cost"].sel(controller=n).values for n in names}
    paper = next(n for n in names if n.startswith("paper's nominal"))
    expected = compare_controllers(costs, ds["J_ideal"].values, baselines=[REPLAY, paper])
    table = view.summary.object
    for name in names:
        c = expected[name]
        row = next(line for line in table.splitlines() if f"</span> {name} |" in line)
        assert f"| {c.mean_cost:.4g} |" in row
        assert f"{100 * c.gap.mean:.1f} % [{100 * c.gap.ci[0]:.1f}, {100 * c.gap.ci[1]:.1f}]" in row
        if name not in (REPLAY,):
            a = c.advantages[REPLAY]
            assert f"{100 * a.ratio_of_means:.1f} % [{100 * a.ci[0]:.1f}, {100 * a.ci[1]:.1f}]" in row
        assert f"color:{data.controller_colour(name)}" in row
    assert "bootstrap 95 % interval" in table
    # The closed loops drawn are the stored ones, one line per controller.
    first = int(ds["validation_scenario"].values[0])
    y = _source(view.loops.object, "closed_loop_y_position")
    assert set(y) == {"t", *names}
    for name in names:
        np.testing.assert_array_equal(y[name], ds["y"].sel(controller=name, validation_scenario=first).values[:, 0])
    view.scenario.value = 5
    u = _source(view.loops.object, "closed_loop_u_force")
    stored = ds["u"].sel(controller=IDEAL_REPLAY, validation_scenario=5).values[:, 0]
    np.testing.assert_array_equal(u[IDEAL_REPLAY][:-1], stored[:-1])
    assert "Validation scenario 5" in view.caption.object
    view.scenario_source.selected.indices = [2]  # a tap on the first controller's scenario 2
    assert view.scenario.value == 2
    # The ideal replay reproduces J*: the stored closed loop is the optimum.
    np.testing.assert_allclose(ds["cost"].sel(controller=IDEAL_REPLAY).values, ds["J_ideal"].values, rtol=1e-12)


def test_the_report_and_the_controllers_view_render_the_same_rows():
    from closed_loop.baselines import REPLAY
    from closed_loop.metrics import compare_controllers, controller_rows_markdown
    from dashboards.views import controllers_table

    rng = np.random.default_rng(5)
    j_star = -30 + rng.normal(0, 1, 15)
    paper = "paper's nominal learner (M=2, m=6)"
    costs = {
        REPLAY: j_star + 3,
        paper: j_star + 5 + rng.normal(0, 1, 15),
        "learned": j_star + 1 + rng.uniform(0, 1, 15),
    }
    comparisons = compare_controllers(costs, j_star, baselines=[REPLAY, paper], n_bootstrap=200)
    rows = data.comparison_rows(comparisons, {}, {"learned": {"median_s": 4e-5, "p99_s": 2e-4, "mean_s": 5e-5}})
    rows[2].update(gap=0.4321, gap_low=0.4, gap_high=0.5)  # whatever a row says, both tables show
    report = controller_rows_markdown(rows, j_star_mean=float(j_star.mean()), headline=REPLAY).splitlines()
    view = controllers_table(rows).splitlines()
    for i, row in enumerate(rows):
        assert f"| {row['gap']:.2%} [{row['gap_low']:.2%}, {row['gap_high']:.2%}] |" in report[3 + i]
        low, high = 100 * row["gap_low"], 100 * row["gap_high"]
        assert f"| {100 * row['gap']:.1f} % [{low:.1f}, {high:.1f}] |" in view[2 + i]
    assert "| 43.21% [40.00%, 50.00%] |" in report[5] and "| 43.2 % [40.0, 50.0] |" in view[4]
    assert "40 µs / 200 µs / 50 µs" in report[5] and "40 µs / 200 µs |" in view[4]


def test_a_controller_added_later_appears_with_its_own_colour(baselines_root):
    from dashboards.views import ControllersView

    root, _records, url = baselines_root
    ds = xr.open_zarr(url).load()
    extra = ds.isel(controller=[4]).assign_coords(controller=["distilled NMPC (issue 15)"])
    grown = xr.concat([ds, extra], dim="controller", data_vars="minimal", coords="minimal", compat="override")
    view = ControllersView()
    view.show(grown.assign_attrs(ds.attrs), "grown")
    assert "</span> distilled NMPC (issue 15) |" in view.summary.object
    assert data.controller_colour("distilled NMPC (issue 15)") not in data.ROLE_COLOURS.values()
    assert "distilled NMPC (issue 15)" in _source(view.loops.object, "closed_loop_y_position")


def test_without_a_baselines_stage_the_sweep_cell_is_shown_and_says_so(factory_root):
    root, _records = factory_root
    board = FactoryDashboard(str(root), refresh_period_ms=0)
    assert board.baselines_selector.options == []
    board.tabs.active = 1
    assert "The baselines stage was not run" in board.controllers.heading.object
    assert "| not run |" in board.controllers.summary.object
    assert board.controllers.closed_loops.visible is False


def test_colours_and_labels_a_control_engineer_reads(reactor):
    assert data.controller_colour("J_learned") == data.controller_colour("learned (M=10, m=200)")
    assert data.controller_colour("J_nominal") == data.controller_colour("paper's nominal learner (M=10, m=200)")
    assert data.controller_colour("J_ideal") == data.controller_colour("ideal replay") == "#000000"
    assert reactor.axis_label("x3") == "temperature x3 [-]"
    assert reactor.axis_label("time") == "time [time units]"
    assert data.class_labels(reactor, 3) == ["u_min (0.049)", "interior (0.11)", "u_max (0.449)"]
    assert data.class_labels(None, 3) == ["1", "2", "3"]


def test_a_plant_naming_an_unknown_variable_is_refused(van_der_pol):
    import dataclasses

    with pytest.raises(ValueError, match=r"display_names names \['speed'\]"):
        dataclasses.replace(van_der_pol, name="vdp_bad", display_names={"speed": "speed"})
    with pytest.raises(ValueError, match="class_names has 2 entries, expected 3"):
        dataclasses.replace(van_der_pol, name="vdp_bad", class_names=("a", "b"))


def test_the_switching_times_are_where_the_input_class_changes(van_der_pol):
    time = np.arange(6) * 0.1
    u = np.array([[-1.0], [-1.0], [0.0], [1.0], [1.0], [np.nan]])
    np.testing.assert_allclose(data.switching_times(time, u, van_der_pol), [0.2, 0.3])


def test_the_controllers_tab_shows_every_certificate_under_the_root(tmp_path):
    import json

    from tasks.certify import controller_certificates

    record = {
        "controllers": ["exported controller (deployable)", "nominal replay"],
        "scenario": [1, 0],
        "J_ideal": [2.0, 1.0],
        "cost": {"exported controller (deployable)": [2.1, 1.0], "nominal replay": [3.0, 1.5]},
        "bounds_held": {"exported controller (deployable)": [True, True], "nominal replay": [True, False]},
        "mean_step_seconds": {"exported controller (deployable)": 3e-4, "nominal replay": 1e-6},
    }
    certificates = controller_certificates([record], epsilon=0.5, delta=0.25, gap=0.1)
    assert [c["failures"] for c in certificates] == [0, 2] and certificates[1]["bound_violations"] == 1
    document = {
        "controller": {"directory": "/x/deployable", "sha256": "ab" * 32},
        "plant": "van_der_pol",
        "n_scenarios": 2,
        "sampling_law": {"seed": 4_000_001, "horizon": 20},
        "statement": "with confidence 1 - 0.25, P(gap <= 0.1 and bounds held) >= 1 - 0.5",
        "allowed_failures": 0,
        "epsilon": 0.5,
        "delta": 0.25,
        "gap": 0.1,
        "controllers": certificates,
    }
    (tmp_path / "runs" / "cert").mkdir(parents=True)
    (tmp_path / "runs" / "cert" / "certificate.json").write_text(json.dumps(document))
    assert catalog.list_certificates(str(tmp_path)) == ["runs/cert"]
    board = FactoryDashboard(str(tmp_path), refresh_period_ms=0)
    board.tabs.active = 1  # Controllers
    shown = board.certificates.body.object
    assert "`runs/cert/certificate.json`" in shown
    assert "| exported controller (deployable) | 2 | 0 (0) | yes |" in shown
    assert "| nominal replay | 2 | 2 (1) | no |" in shown


def test_the_controllers_tab_shows_each_runs_deployable_controller_without_baselines(tmp_path):
    """A reproduce run without --baselines has no baselines.zarr; its deployable controller
    (deployable.json beside the report) is still shown, in the served app and the export."""
    import json

    summary = {
        "directory": "/x/controllers/deployable",
        "design": {"kalman": {"kind": "ekf", "sigma_y": 0.05, "anchor_steps": [20, 40], "anchor_sigma_y": 1e-3}},
        "samples": 480,
        "scenarios": 6,
        "mean_J": 1.234,
        "gap": 0.031,
        "gap_ci": [0.02, 0.045],
        "replay_gap": 0.12,
        "replay_gap_ci": [0.08, 0.16],
        "replay_minus_J": 0.1,
        "replay_minus_J_ci": [0.05, 0.15],
        "step_seconds": {"median_s": 3e-4, "p99_s": 9e-4, "mean_s": 3.5e-4, "scenarios": 5},
        "native": {"skipped": "no C compiler"},
    }
    (tmp_path / "runs" / "own").mkdir(parents=True)
    (tmp_path / "runs" / "own" / "deployable.json").write_text(json.dumps(summary))
    assert catalog.list_deployables(str(tmp_path)) == ["runs/own"]
    board = FactoryDashboard(str(tmp_path), refresh_period_ms=0)
    board.tabs.active = 1  # Controllers
    shown = board.deployables.body.object
    assert "`runs/own/deployable.json`" in shown and "### The deployable output feedback" in shown
    assert "| deployable output feedback | 1.234 | 3.10 % [2.00, 4.50] |" in shown
    assert "at steps 20, 40" in shown and "it beats the nominal replay" in shown
