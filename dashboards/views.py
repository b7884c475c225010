"""The dashboard's four views, each a Panel layout over a lazily opened Dataset.

* :class:`CampaignView` — one store: status and live progress, config, solve times,
  iterations, failures, inputs, parameter dispersion, the first trajectories;
* :class:`ExplorerView` — one scenario of a store (by id, or a tap on the parameter
  scatter): x, u, y with the observation window M and the m harvested samples;
* :class:`LearningView` — one sweep cell: confusion matrices, accuracy against m;
* :class:`TradeoffView` — the sweep grid: curves and heat map with intervals,
  per-scenario costs of every controller, gaps to J*;
* :class:`ControllersView`, :class:`DeployableView`, :class:`CertificateView` — every
  controller of the baselines stage, the deployable controller of each reproduce run,
  each certify run's certificate.

Numbers and figures come from :mod:`figures`; a view only holds widgets and panes.
With ``static=True`` (the HTML export) the widgets are hidden and a line says what
was chosen, since nothing runs Python behind an exported page.
"""

from __future__ import annotations

import json

import numpy as np
import panel as pn
import xarray as xr
from bokeh.layouts import column

from closed_loop.metrics import seconds_text
from figures import data, interactive, static
from storage import schema
from tasks.certify import certificate_markdown
from tasks.deployable import deployable_markdown

# Figures scale with the window (their aspect kept), up to their drawn size.
MPL = dict(dpi=90, tight=False, format="png", sizing_mode="scale_width", max_width=900)


def _laid_out(figure):
    """The report's figures are laid out when saved; shown here, lay them out first."""
    if figure.get_layout_engine() is None:
        figure.tight_layout()
    return figure


def _held(method):
    """Send a redraw's changes to the browser in one message: every pane of a view
    changes at once, never a new table beside an old figure."""

    def held(self, *args, **kwargs):
        with pn.io.hold():
            return method(self, *args, **kwargs)

    held.__name__, held.__doc__ = method.__name__, method.__doc__
    return held


def _table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def _pct(value: float) -> str:
    return "–" if not np.isfinite(value) else f"{100 * value:.1f} %"


class _View:
    def __init__(self, static_export: bool):
        self.static = static_export
        self.message = pn.pane.Markdown("", sizing_mode="stretch_width")
        self.snapshot = pn.pane.Markdown("", sizing_mode="stretch_width")

    def _controls(self, *widgets) -> pn.Row:
        """The widgets, or in an export the line that says what they were set to."""
        return self.snapshot if self.static else pn.Row(*widgets)

    def say(self, text: str) -> None:
        self.message.object = text
        self.body.visible = not text


# --------------------------------------------------------------------------- campaign


class CampaignView(_View):
    def __init__(self, static_export: bool = False):
        super().__init__(static_export)
        self.title = pn.pane.Markdown("", sizing_mode="stretch_width")
        self.progress = pn.indicators.Progress(value=0, max=100, width=320, bar_color="success")
        self.progress_label = pn.pane.Markdown("")
        self.counts = pn.pane.Markdown("", width=320)
        self.failures = pn.pane.Markdown("", width=420)
        self.config = pn.pane.Markdown("", width=420)
        self.quantiles = pn.pane.Markdown("")
        self.ratios = pn.pane.Markdown("")
        self.solve_time_plot = pn.pane.Matplotlib(None, **MPL)
        self.iteration_plot = pn.pane.Matplotlib(None, **MPL)
        self.input_plot = pn.pane.Matplotlib(None, **MPL)
        self.dispersion_plot = pn.pane.Matplotlib(None, **MPL)
        self.trajectory_plot = pn.pane.Matplotlib(None, **MPL)
        self.body = pn.Column(
            pn.Row(
                pn.Column("### Status", self.progress_label, self.progress, self.counts),
                pn.Column("### Failures", self.failures),
                pn.Column("### Campaign config", self.config),
            ),
            pn.Row(pn.Column(self.solve_time_plot, self.quantiles), self.iteration_plot),
            pn.Row(self.input_plot, pn.Column(self.dispersion_plot, self.ratios)),
            self.trajectory_plot,
        )
        self.damage = pn.pane.Markdown("", sizing_mode="stretch_width")
        self.layout = pn.Column(
            self.title, self.message, self.damage, self.body, sizing_mode="stretch_width", name="Campaign"
        )

    def warn(self, damage: list[str]) -> None:
        """Damage the cheap checks found (:func:`storage.integrity.cheap_damage`); empty: none."""
        self.damage.object = (
            "**Warning: this store is damaged** (`mpc-factory check` reports it in full):\n\n"
            + "\n".join(f"- {line}" for line in damage)
            if damage
            else ""
        )

    @_held
    def show(self, ds: xr.Dataset, name: str) -> None:
        from dashboards.catalog import campaign_name

        counts = data.status_counts(ds)
        done, n_chunks = data.chunk_progress(ds)
        self.title.object = (
            f"## Campaign {campaign_name(name)}\n"
            f"`{name}`: model `{ds.attrs.get('model')}`, {ds.sizes['scenario']} scenarios, "
            f"horizon {ds.sizes['time'] - 1}, chunks of {ds.attrs.get('chunk_size')}"
        )
        self.say("")
        solved = schema.solved_count(counts)
        self.progress.value = int(round(100 * data.solved_fraction(counts)))
        self.progress_label.object = (
            f"**{solved} / {sum(counts.values())} solved ({100 * data.solved_fraction(counts):.0f} %)**, "
            f"{done} / {n_chunks} chunks done"
        )
        total = sum(counts.values())
        self.counts.object = _table(
            ["status", "scenarios"], [[k, v] for k, v in counts.items()] + [["**total**", f"**{total}**"]]
        )
        failed = data.failures(ds)
        self.failures.object = (
            _table(
                ["scenario", "solver status", "attempts", "iterations"],
                [[f["scenario"], f["solver_status"], f["attempts"], f["iterations"]] for f in failed],
            )
            + (
                f"\n\n(first {len(failed)} of {counts.get('failed', 0)})"
                if counts.get("failed", 0) > len(failed)
                else ""
            )
            if failed
            else "no failed scenario"
        )
        self.config.object = "```json\n" + json.dumps(data.campaign_config(ds), indent=2, sort_keys=True) + "\n```"
        q = data.solve_time_quantiles(ds)
        self.quantiles.object = _table(
            ["max" if p == 1.0 else f"p{100 * p:g}" for p in q], [[f"{v:.3g} s" for v in q.values()]]
        )
        summary = data.ratio_summary(data.parameter_ratios(ds))
        stats = ("mean", "std", "min", "p5", "median", "p95", "max")
        self.ratios.object = _table(
            ["param", *stats], [[n, *(f"{s[k]:.3g}" for k in stats)] for n, s in summary.items()]
        )
        self.solve_time_plot.object = _laid_out(static.solve_time_cdf(ds))
        self.iteration_plot.object = _laid_out(static.iteration_histogram(ds))
        self.input_plot.object = _laid_out(static.optimal_input_histogram(ds, data.MAX_INPUT_SCENARIOS))
        if data.is_nominal(ds):  # every w is w0: nothing to disperse, and no w_sigma was used
            self.ratios.object = (
                "**Nominal campaign**: every scenario is solved at the nominal parameters w = w0 "
                "(`nominal_w`); the config's `w_sigma` is not used."
            )
            self.dispersion_plot.visible = False
        else:
            self.dispersion_plot.visible = True
            self.dispersion_plot.object = _laid_out(static.parameter_dispersion(ds, "Parameter dispersion"))
        self.trajectory_plot.object = _laid_out(static.trajectories(ds))


# --------------------------------------------------------------------------- explorer


def _window_defaults(plant, horizon: int) -> tuple[int, int]:
    """The (M, m) the explorer opens on: the plant's own study sizes (its M, its largest
    swept m that fits the horizon), else a quarter and a half of the horizon."""
    sizes = getattr(plant, "study_sizes", None)
    if sizes is not None and sizes.M < horizon:
        fitting = [m for m in sizes.m_values if sizes.M + m <= horizon]
        return sizes.M, max(fitting) if fitting else max(1, horizon - sizes.M)
    M = min(10, horizon // 4)
    return M, max(1, min(horizon - M, horizon // 2))


class ExplorerView(_View):
    def __init__(self, static_export: bool = False):
        super().__init__(static_export)
        self.ds: xr.Dataset | None = None
        self.table: dict | None = None
        self.figures: interactive.TrajectoryFigures | None = None
        self.scenario = pn.widgets.IntInput(label="Scenario id", value=0, start=0, width=140)
        self.M = pn.widgets.IntInput(label="Observation window M", value=4, start=0, width=170)
        self.m = pn.widgets.IntInput(label="Harvested samples m", value=4, start=1, width=170)
        self.x_axis = pn.widgets.Select(label="Scatter x", width=150)
        self.y_axis = pn.widgets.Select(label="Scatter y", width=150)
        self.scatter = pn.pane.Bokeh(None)
        self.plots = pn.pane.Bokeh(None)
        self.caption = pn.pane.Markdown("", sizing_mode="stretch_width")
        self.problem = pn.pane.Markdown("", sizing_mode="stretch_width")
        self.plots.sizing_mode = "stretch_width"
        self.body = pn.Column(
            self._controls(self.scenario, self.M, self.m, self.x_axis, self.y_axis),
            self.caption,
            self.problem,
            pn.Row(self.scatter, self.plots, sizing_mode="stretch_width"),
            sizing_mode="stretch_width",
        )
        self.layout = pn.Column(self.message, self.body, sizing_mode="stretch_width", name="Trajectory explorer")
        self._busy = False
        for widget in (self.scenario, self.M, self.m):
            widget.param.watch(lambda _e: self._draw_trajectory(), "value")
        for widget in (self.x_axis, self.y_axis):
            widget.param.watch(lambda _e: self._draw_scatter(), "value")

    @_held
    def show(self, ds: xr.Dataset, name: str) -> None:
        self.ds, self.name = ds, name
        self.table = data.scenario_table(ds)
        horizon = ds.sizes["time"] - 1
        solved = data.solved_scenarios(ds)
        ids = ds["scenario"].values
        columns = interactive.scatter_columns(ds)
        x, y = interactive.default_scatter_axes(ds)
        M, m = _window_defaults(data.plant_of(ds.attrs.get("model")), horizon)
        self._busy = True
        try:
            self.scenario.start, self.scenario.end = int(ids[0]), int(ids[-1])
            self.scenario.value = int(solved[0]) if solved.size else int(ids[0])
            self.M.end = horizon - 1
            self.M.value = M
            self.m.end = horizon
            self.m.value = m
            self.x_axis.options, self.y_axis.options = columns, columns
            self.x_axis.value, self.y_axis.value = x, y
        finally:
            self._busy = False
        self.say("")
        self._draw_scatter()
        self._draw_trajectory()

    def _row_of(self, scenario: int) -> int | None:
        rows = np.flatnonzero(self.table["scenario"] == scenario)
        return int(rows[0]) if rows.size else None

    @_held
    def _draw_scatter(self) -> None:
        if self._busy or self.ds is None:
            return
        meanings = data.status_meanings(self.ds)
        plot, source = interactive.parameter_scatter(
            self.table, meanings, self.x_axis.value, self.y_axis.value, self._row_of(self.scenario.value)
        )
        if not self.static:  # an exported page runs no Python
            source.selected.on_change("indices", self._on_tap)
        self.scatter_source = source
        self.scatter.object = plot

    def _on_tap(self, _attr, _old, new) -> None:
        if new:
            self.scenario.value = int(self.scatter_source.data["scenario"][new[0]])

    @_held
    def _draw_trajectory(self) -> None:
        if self._busy or self.ds is None:
            return
        sid, M, m = int(self.scenario.value), int(self.M.value), int(self.m.value)
        try:
            scenario = data.scenario_trajectory(self.ds, sid)
            ks = data.harvested_samples(self.ds.sizes["time"] - 1, M, m)
        except ValueError as error:
            self.problem.object = f"**Cannot draw:** {error}"
            self.caption.object = f"Scenario {sid}, M = {M}, m = {m}: not drawn."
            self.plots.visible = False
            return
        meanings = data.status_meanings(self.ds)
        status = meanings.get(int(scenario["status"].values), "unknown")
        ratios = data.parameter_ratios(self.ds.isel(scenario=[self._row_of(sid)])).values[0]
        w = ", ".join(f"{p} {r:.3f}" for p, r in zip(self.ds["param"].values, ratios, strict=True))
        self.caption.object = (
            f"**Scenario {sid}** ({status}), J* = {float(scenario['cost']):.4g}, w / w0: {w}. "
            f"Window M = {M}: each sample sees y_k ... y_(k-M) (first window shaded green); "
            f"m = {m} samples at k = {ks[0]} ... {ks[-1]} (shaded violet, marked)."
        )
        self.snapshot.object = f"Static export: scenario {sid}, M = {M}, m = {m} (the served dashboard chooses them)."
        if status not in schema.SOLVED_MEANINGS:
            self.problem.object = f"Scenario {sid} is {status}: it has no trajectory to draw."
            self.plots.visible = False
            return
        self.problem.object = ""
        # One set of figures per store, their data replaced in place: a served session's
        # document then holds one figure per view, however often the scenario changes.
        if self.figures is None or self.figures.store is not self.ds:
            self.figures = interactive.TrajectoryFigures(scenario, M, m, data.plant_of(self.ds.attrs.get("model")))
            self.figures.store = self.ds
            self.plots.object = column(*self.figures.plots, sizing_mode="stretch_width")
        else:
            self.figures.update(scenario, M, m)
        self.plots.visible = True
        row = self._row_of(sid)
        source = getattr(self, "scatter_source", None)
        if (
            source is not None
            and row is not None
            and row < len(source.data["scenario"])
            and list(source.selected.indices) != [row]
        ):
            source.selected.indices = [row]


# --------------------------------------------------------------------------- sweep views


def _cell_widgets(names=("M", "m", "n_q", "learner", "seed"), width=110) -> dict[str, pn.widgets.Select]:
    return {dim: pn.widgets.Select(label=dim, width=width if dim != "learner" else 200) for dim in names}


def _set_options(widgets: dict, grid: dict, defaults: dict) -> None:
    for dim, widget in widgets.items():
        widget.options = list(grid[dim])
        widget.value = defaults.get(dim, grid[dim][0])


class LearningView(_View):
    def __init__(self, static_export: bool = False):
        super().__init__(static_export)
        self.results: xr.Dataset | None = None
        self.records: list[dict] = []
        self.cell = _cell_widgets()
        self.confusion = pn.pane.Matplotlib(None, **MPL)
        self.accuracy = pn.pane.Bokeh(None, sizing_mode="stretch_width")
        self.scores = pn.pane.Markdown("", width=520)
        self.body = pn.Column(
            self._controls(*self.cell.values()), pn.Row(self.confusion, pn.Column(self.scores, self.accuracy))
        )
        self.layout = pn.Column(self.message, self.body, sizing_mode="stretch_width", name="Learning")
        self._busy = False
        for widget in self.cell.values():
            widget.param.watch(lambda _e: self._draw(), "value")

    @_held
    def show(self, results: xr.Dataset, records: list[dict], name: str) -> None:
        self.results, self.records, self.name = results, records, name
        grid = data.grid(results)
        self._busy = True
        try:
            _set_options(self.cell, grid, {"m": grid["m"][-1]})
        finally:
            self._busy = False
        self.say("")
        self._draw()

    def current_cell(self) -> dict:
        return {dim: widget.value for dim, widget in self.cell.items()}

    @staticmethod
    def _plant(record: dict | None):
        """The training campaign's plant, whose input bins name the classes."""
        try:
            return data.plant_of(json.loads(record["context"]["train"])["model"])
        except (TypeError, KeyError, ValueError):
            return None

    @_held
    def _draw(self) -> None:
        if self._busy or self.results is None:
            return
        cell = self.current_cell()
        record = data.record_of(self.records, cell)
        label = ", ".join(f"{k} = {v}" for k, v in cell.items())
        self.snapshot.object = f"Static export: cell {label}."
        rows = []
        if record is None:
            self.scores.object = f"No cell record for {label} under `{self.name}/cells`."
        else:
            estimates = record.get("score_estimates", {})
            for split in ("by_scenario", "by_sample"):
                for side in ("train", "test"):
                    matrix = data.confusion(record, split, side)
                    if matrix is not None:
                        shown = f"test ({estimates[split]})" if side == "test" and split in estimates else side
                        rows.append([split.replace("_", " "), shown, _pct(data.accuracy_of(matrix)), int(matrix.sum())])
            self.scores.object = (
                f"**Cell {label}**\n\n"
                + _table(["split", "set", "accuracy", "samples"], rows)
                + "".join(f"\n\n{k.replace('_', ' ')}: {v}" for k, v in estimates.items())
            )
        self.confusion.object = _laid_out(static.cell_confusion(record or {"cell": cell}, self._plant(record)))
        self.accuracy.object = interactive.accuracy_plot(
            data.accuracies(self.results, cell["M"], cell["n_q"], cell["learner"]), cell["m"]
        )


class TradeoffView(_View):
    def __init__(self, static_export: bool = False):
        super().__init__(static_export)
        self.results: xr.Dataset | None = None
        self.variable = pn.widgets.Select(label="Metric", width=260)
        self.grid_widgets = _cell_widgets(("n_q", "learner"))
        self.cell = _cell_widgets(("M", "m", "seed"))
        self.curves = pn.pane.Bokeh(None, sizing_mode="stretch_width")
        self.heat = pn.pane.Bokeh(None, sizing_mode="stretch_width")
        self.costs = pn.pane.Bokeh(None, sizing_mode="stretch_width")
        self.gaps = pn.pane.Matplotlib(None, **MPL)
        self.summary = pn.pane.Markdown("", width=640)
        self.body = pn.Column(
            self._controls(self.variable, *self.grid_widgets.values()),
            pn.Row(self.curves, self.heat, sizing_mode="stretch_width"),
            "### Per validation scenario, one cell",
            pn.Row(*self.cell.values()) if not static_export else pn.Spacer(height=0),
            self.summary,
            pn.Row(self.costs, self.gaps, sizing_mode="stretch_width"),
            sizing_mode="stretch_width",
        )
        self.layout = pn.Column(self.message, self.body, sizing_mode="stretch_width", name="Trade-off")
        self._busy = False
        for widget in (self.variable, *self.grid_widgets.values()):
            widget.param.watch(lambda _e: self._draw_grid(), "value")
        for widget in (*self.cell.values(), *self.grid_widgets.values()):
            widget.param.watch(lambda _e: self._draw_cell(), "value")

    @_held
    def show(self, results: xr.Dataset, name: str) -> None:
        self.results, self.name = results, name
        grid = data.grid(results)
        variables = data.scalar_variables(results)
        self._busy = True
        try:
            self.variable.options = variables
            self.variable.value = next(
                (v for v in ("recovered_ratio_of_means", "recovered_advantage") if v in variables), variables[0]
            )
            _set_options(self.grid_widgets, grid, {})
            _set_options(self.cell, grid, {"m": grid["m"][-1]})
        finally:
            self._busy = False
        self.say("")
        self._draw_grid()
        self._draw_cell()

    @_held
    def _draw_grid(self) -> None:
        if self._busy or self.results is None:
            return
        n_q, learner = self.grid_widgets["n_q"].value, self.grid_widgets["learner"].value
        curve = data.curves(self.results, self.variable.value, n_q, learner)
        self.curves.object = interactive.tradeoff_curves(curve, self.variable.value)
        self.heat.object = interactive.heat_map_figure(curve, self.variable.value)

    def current_cell(self) -> dict:
        cell = {dim: w.value for dim, w in self.cell.items()}
        cell.update({dim: w.value for dim, w in self.grid_widgets.items()})
        return {dim: cell[dim] for dim in data.GRID_DIMS}

    @_held
    def _draw_cell(self) -> None:
        if self._busy or self.results is None:
            return
        cell = self.current_cell()
        costs = data.controller_costs(self.results, cell)
        gaps = data.gaps_to_ideal(costs)
        steps = data.step_times(self.results, cell)
        rows = []
        for name, values in costs.items():
            gap = gaps.get(name)
            rows.append(
                [
                    data.controller_label(name),
                    f"{np.nanmean(values):.4g}",
                    "–" if gap is None else _pct(float(np.nanmean(gap))),
                    "–" if gap is None else _pct(float(np.nanmedian(gap))),
                    f"{steps[name[2:]] * 1e3:.3g} ms" if name[2:] in steps else "not recorded",
                ]
            )
        label = ", ".join(f"{k} = {v}" for k, v in cell.items())
        self.snapshot.object = f"Static export: grid n_q = {cell['n_q']}, {cell['learner']}; cell {label}."
        self.summary.object = f"**Cell {label}** ({len(costs['J_ideal'])} validation scenarios)\n\n" + _table(
            ["controller", "mean J", "mean gap to J*", "median gap", "on-line time per step"], rows
        )
        scenarios = np.asarray(self.results["validation_scenario"].values)
        self.costs.object = interactive.controller_costs_figure(costs, scenarios)
        self.gaps.object = _laid_out(static.gap_distributions(costs))


# --------------------------------------------------------------------------- controllers


def _interval_pct(value, low, high) -> str:
    return (
        "–" if value is None or not np.isfinite(value) else f"{100 * value:.1f} % [{100 * low:.1f}, {100 * high:.1f}]"
    )


def _advantage_text(advantage: dict | None) -> str:
    if advantage is None:
        return "(baseline)"
    return _interval_pct(advantage["value"], advantage["low"], advantage["high"])


def controllers_table(rows: list[dict], j_star_mean: float | None = None, *, replay: bool = True) -> str:
    """The Controllers view's table of closed_loop.metrics.controller_rows (coloured by
    figures.data): percentages, intervals named in the header; without a ``replay`` (a
    sweep cell) its column says so."""
    header = [
        "controller",
        "knows",
        "mean J",
        "mean gap to J* [bootstrap 95 % interval]",
        "advantage recovered over the nominal replay [interval]",
        "advantage recovered over the paper's nominal [interval]",
        "on-line time per step, median / p99",
    ]
    lines = []
    if j_star_mean is not None:
        lines.append(["ideal J* (w known, open loop)", "x0, w", f"{j_star_mean:.4g}", "0 %", "100 %", "100 %", "–"])
    for r in rows:
        colour = f'<span style="color:{r["colour"]}">&#9632;</span> '
        lines.append(
            [
                colour + r["controller"],
                r["knows"],
                f"{r['mean_J']:.4g}",
                _interval_pct(r["gap"], r["gap_low"], r["gap_high"]),
                _advantage_text(r["vs_headline"]) if replay else "not run",
                _advantage_text(r["vs_paper"]),
                " / ".join(seconds_text(r[key], missing="not recorded") for key in ("median_s", "p99_s"))
                if r["median_s"] is not None
                else "not recorded",
            ]
        )
    return _table(header, lines)


class ControllersView(_View):
    """Every controller of the baselines stage (``baselines.zarr``) side by side on one
    (M, m) cell, and one validation scenario's closed loops; the sweep's controllers of
    one cell when the baselines stage was not run."""

    def __init__(self, static_export: bool = False):
        super().__init__(static_export)
        self.baselines: xr.Dataset | None = None
        self.figures: interactive.ClosedLoopFigures | None = None
        self.heading = pn.pane.Markdown("", sizing_mode="stretch_width")
        self.summary = pn.pane.Markdown("", sizing_mode="stretch_width")
        self.gap_time = pn.pane.Bokeh(None, sizing_mode="stretch_width")
        self.scenario_plot = pn.pane.Bokeh(None, sizing_mode="stretch_width")
        self.scenario = pn.widgets.Select(label="Validation scenario", width=200)
        self.caption = pn.pane.Markdown("", sizing_mode="stretch_width")
        self.loops = pn.pane.Bokeh(None, sizing_mode="stretch_width")
        self.closed_loops = pn.Column(
            "### Closed loops of one validation scenario",
            self._controls(self.scenario),
            self.scenario_plot,
            self.caption,
            self.loops,
            sizing_mode="stretch_width",
        )
        self.body = pn.Column(self.heading, self.summary, self.gap_time, self.closed_loops, sizing_mode="stretch_width")
        self.layout = pn.Column(self.message, self.body, sizing_mode="stretch_width", name="Controllers")
        self._busy = False
        self.scenario.param.watch(lambda _e: self._draw_scenario(), "value")

    @_held
    def show(self, baselines: xr.Dataset, name: str) -> None:
        """Every controller ``baselines`` holds, whatever they are."""
        self.baselines, self.name = baselines, name
        self.plant = data.baselines_plant(baselines)
        fit = data.baselines_context(baselines)["fit"]
        settings = data.baselines_context(baselines)["settings"]
        rows = data.baselines_rows(baselines)
        j_star = float(np.mean(baselines["J_ideal"].values))
        n = rows[0]["n"] if rows else 0
        self.heading.object = (
            f"## Every controller on the validation cloud\n"
            f"`{name}/baselines.zarr`: {len(rows)} controllers on {n} validation scenarios; the window feedbacks "
            f"fitted at M = {fit['M']}, m = {fit['m']} ({fit['learner']}, seed {fit['seed']}); NMPCs re-solve every "
            f"K = {settings['every']} steps. Gap to J*: (J - J*) / |J*|, 0 % is the optimum with w known; "
            "advantage recovered over a baseline b: (mean J_b - mean J) / (mean J_b - mean J*), 100 % recovers all "
            "that knowing w adds to b, < 0 % is worse than b. Intervals: bootstrap 95 % (paired, over scenarios)."
        )
        self.heading.object += f" Mean J* (the ideal replay's mean J): {j_star:.4g}."
        self.summary.object = controllers_table(rows)
        self.gap_time.object = interactive.controllers_gap_time(rows)
        self.gap_time.visible = True
        ids = [int(s) for s in baselines["validation_scenario"].values]
        self._gaps = data.scenario_gaps(baselines)
        self._ids = np.asarray(ids)
        self.say("")
        if not data.has_closed_loops(baselines):
            self.closed_loops.visible = False
            self.caption.object = ""
            self.summary.object += (
                "\n\nThis `baselines.zarr` holds no closed-loop trajectories (written before they were stored): "
                "rerun `mpc-factory reproduce --baselines` (or the baselines flow) to record them."
            )
            return
        self.closed_loops.visible = True
        self._busy = True
        try:
            self.scenario.options = ids
            self.scenario.value = ids[0]
        finally:
            self._busy = False
        self._draw_scenario()

    @_held
    def show_sweep(self, results: xr.Dataset, cell: dict, name: str) -> None:
        """No baselines stage: the sweep cell's controllers, said plainly."""
        self.baselines = None
        rows, left_out = data.sweep_rows(results, cell)
        label = ", ".join(f"{k} = {v}" for k, v in cell.items())
        self.heading.object = (
            "## Controllers of one sweep cell\n"
            f"**The baselines stage was not run** (no `baselines.zarr` under the root): shown are the sweep's "
            f"controllers of `{name}`, cell {label}. The nominal replay, the NMPCs and the on-line times come with "
            "`mpc-factory reproduce --baselines`."
            + (f" {left_out} scenario(s) without every cost are left out." if left_out else "")
        )
        j_star = controller_costs_mean(results, cell)
        self.summary.object = controllers_table(rows, j_star, replay=False)
        self.gap_time.visible = False
        self.closed_loops.visible = False
        self.say("")

    @_held
    def _draw_scenario(self) -> None:
        if self._busy or self.baselines is None or self.scenario.value is None:
            return
        sid = int(self.scenario.value)
        loop = data.closed_loop(self.baselines, sid)
        from closed_loop.baselines import IDEAL_REPLAY

        plot, source = interactive.scenario_gaps_figure(self._gaps, self._ids, sid)
        if not self.static:
            source.selected.on_change("indices", self._on_tap)
        self.scenario_source = source
        self.scenario_plot.object = plot
        if self.figures is None or self.figures.store is not self.baselines:
            self.figures = interactive.ClosedLoopFigures(loop, self.plant, IDEAL_REPLAY)
            self.figures.store = self.baselines
            self.loops.object = column(*self.figures.plots, sizing_mode="stretch_width")
        else:
            self.figures.update(loop)
        switches = self.figures.switching_times
        self.caption.object = (
            f"**Validation scenario {sid}**: J* = {float(loop['J_ideal']):.4g}. Every controller's closed loop on "
            "the true plant; black dashed: the ideal replay (the optimum with w known, what J* is the cost of); "
            "dotted: the input bounds; dash-dot verticals: the optimum's "
            f"{len(switches)} switching times (its input class changes)"
            + (" (first 40 drawn)" if len(switches) > 40 else "")
            + ". Click a legend entry to hide its line."
        )
        self.snapshot.object = f"Static export: validation scenario {sid} (the served dashboard chooses it)."

    def _on_tap(self, _attr, _old, new) -> None:
        if new:
            self.scenario.value = int(self.scenario_source.data["scenario"][new[0]])


def controller_costs_mean(results: xr.Dataset, cell: dict) -> float:
    return float(np.nanmean(data.controller_costs(results, cell)["J_ideal"]))


class CertificateView(_View):
    """The certificates of the certify runs under the root (``certificate.json``): each
    controller's statement, failures and the smallest gap its scenarios certify."""

    def __init__(self, static_export: bool = False):
        super().__init__(static_export)
        self.body = pn.pane.Markdown("", sizing_mode="stretch_width")
        self.layout = pn.Column(self.message, self.body, sizing_mode="stretch_width", name="Certificates")

    def show(self, documents: dict[str, dict]) -> None:
        """``documents``: certificate.json's content by the run's directory under the root."""
        self.say("")
        self.body.object = "\n\n".join(
            f"`{name}/certificate.json`\n\n" + certificate_markdown(document).replace("# ", "### ", 1)
            for name, document in documents.items()
        )


class DeployableView(_View):
    """The deployable output feedback of each reproduce run under the root
    (``deployable.json``): its gap to J* and to the replay, its step times, its C library;
    shown whether or not the baselines stage ran."""

    def __init__(self, static_export: bool = False):
        super().__init__(static_export)
        self.body = pn.pane.Markdown("", sizing_mode="stretch_width")
        self.layout = pn.Column(self.message, self.body, sizing_mode="stretch_width", name="Deployable controller")

    def show(self, summaries: dict[str, dict]) -> None:
        """``summaries``: deployable.json's content by the run's directory under the root."""
        self.say("")
        self.body.object = "\n\n".join(
            f"`{name}/deployable.json`\n\n" + "\n".join(deployable_markdown(summary)).replace("## ", "### ", 1)
            for name, summary in summaries.items()
        )
