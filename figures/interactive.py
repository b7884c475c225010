"""Bokeh figures for the dashboard: hover, zoom, and the parameter scatter's tap.

Each figure's data sits in a ``ColumnDataSource`` with a ``name`` (``trajectory_y``,
``harvested_u``, ``heat_map``, ...), so a browser test reads what is drawn from the
Bokeh document rather than from pixels. Numbers come from :mod:`figures.data`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import xarray as xr
from bokeh.models import (
    BasicTicker,
    ColumnDataSource,
    FactorRange,
    HoverTool,
    LinearColorMapper,
    NumeralTickFormatter,
    TapTool,
)

# Where bokeh's stubs declare them (bokeh.models re-exports them at run time only).
from bokeh.models.annotations import BoxAnnotation, ColorBar, Legend, LegendItem, Span, Title
from bokeh.models.renderers import GlyphRenderer
from bokeh.palettes import Category10_10, Viridis256
from bokeh.plotting import figure

from figures import data

#: The scatter draws at most this many scenarios (the first ones): a browser draws
#: 20 000 points comfortably, not 100 000.
MAX_SCATTER_POINTS = 20_000
STATUS_COLORS = {
    "pending": "#bbbbbb",
    "solved": "#1f77b4",
    "solved_on_fallback": "#ff7f0e",
    "failed": "#d62728",
    "unknown": "#000000",
}
TOOLS = "pan,wheel_zoom,box_zoom,reset,save"


def _color(i: int) -> str:
    return Category10_10[i % len(Category10_10)]


def _legend_right(plot) -> None:
    """Move the plot's legend right of the data, where it hides nothing."""
    for legend in list(plot.legend):
        plot.center = [item for item in plot.center if item is not legend]
        legend.label_text_font_size = "8pt"
        plot.add_layout(legend, "right")


def _finite(values) -> list:
    """Bokeh sends NaN as NaN (a gap in a line); lists of plain floats serialize fastest."""
    return [float(v) for v in np.asarray(values, dtype=float)]


# --------------------------------------------------------------------------- explorer


def scatter_columns(ds: xr.Dataset) -> list[str]:
    """What the parameter scatter can put on an axis: ratios w/w0, x0, J*."""
    return [f"w:{p}" for p in ds["param"].values] + [f"x0:{s}" for s in ds["state"].values] + ["cost"]


def default_scatter_axes(ds: xr.Dataset) -> tuple[str, str]:
    columns = scatter_columns(ds)
    params = [c for c in columns if c.startswith("w:")]
    return (params[0], params[1]) if len(params) > 1 else (params[0], "cost")


def _axis_label(column: str) -> str:
    if column.startswith("w:"):
        return f"{column[2:]} / nominal"
    if column.startswith("x0:"):
        return f"initial {column[3:]}"
    return "J* (optimal cost)"


def parameter_scatter(
    table: dict[str, np.ndarray], meanings: dict[int, str], x: str, y: str, selected: int | None = None
):
    """Scenarios as points over two of ``scatter_columns``; a tap selects one.

    Returns the figure and its source (``parameter_scatter``); the source's
    ``selected.indices`` are row numbers, its ``scenario`` column the ids."""
    n = min(table["scenario"].size, MAX_SCATTER_POINTS)
    status = [meanings.get(int(code), "unknown") for code in table["status"][:n]]
    source = ColumnDataSource(
        dict(
            x=_finite(table[x][:n]),
            y=_finite(table[y][:n]),
            scenario=[int(s) for s in table["scenario"][:n]],
            status=status,
            color=[STATUS_COLORS.get(s, "#000000") for s in status],
            cost=_finite(table["cost"][:n]),
        ),
        name="parameter_scatter",
    )
    shown = f" (first {n} of {table['scenario'].size})" if n < table["scenario"].size else ""
    plot = figure(
        width=460,
        height=360,
        tools=TOOLS,
        title=f"Scenarios{shown}: tap one to explore it",
        x_axis_label=_axis_label(x),
        y_axis_label=_axis_label(y),
        name="scatter_figure",
    )
    plot.scatter(
        "x",
        "y",
        source=source,
        size=7,
        color="color",
        alpha=0.7,
        selection_color="black",
        selection_alpha=1.0,
        nonselection_alpha=0.3,
        legend_field="status",
    )
    plot.add_tools(
        TapTool(),
        HoverTool(
            tooltips=[
                ("scenario", "@scenario"),
                ("status", "@status"),
                ("J*", "@cost{0.000}"),
                ("x", "@x{0.000}"),
                ("y", "@y{0.000}"),
            ]
        ),
    )
    _legend_right(plot)
    if selected is not None and 0 <= selected < n:
        source.selected.indices = [int(selected)]
    return plot, source


class TrajectoryFigures:
    """x, u and y of one scenario over time with the receding window of the paper:
    the first window ``y_0 ... y_M`` shaded, the m harvested sample times
    ``k = M ... M+m-1`` shaded lighter, and the samples' outputs and targets u*_k marked.

    ``plots`` are the three figures (outputs, inputs, states), linked in time;
    :meth:`update` redraws them for another scenario, M or m by replacing their data."""

    VARIABLES = (("y", "output", "outputs y"), ("u", "input", "inputs u"), ("x", "state", "states x"))

    def __init__(self, scenario: xr.Dataset, M: int, m: int, plant=None):
        self.plant = plant
        self.sources: dict[str, ColumnDataSource] = {}
        self.marks: dict[str, ColumnDataSource] = {}
        self.windows: dict[str, BoxAnnotation] = {}
        self.harvests: dict[str, BoxAnnotation] = {}
        self.plots: list[figure] = []
        self.titles: dict[str, Title] = {}
        for variable, dim, _ in self.VARIABLES:
            names = [str(n) for n in scenario[dim].values]
            self.sources[variable] = ColumnDataSource(
                {"t": [], **{n: [] for n in names}}, name=f"trajectory_{variable}"
            )
            self.titles[variable] = Title(text="")
            plot = figure(
                height=210,
                sizing_mode="stretch_width",
                tools=TOOLS,
                title=self.titles[variable],
                x_axis_label=data.axis_label(plant, "time"),
                y_axis_label=", ".join(data.axis_label(plant, n) for n in names),
                name=f"trajectory_{variable}_figure",
            )
            if self.plots:
                plot.x_range = self.plots[0].x_range  # linked in time
            for j, name in enumerate(names):
                if variable == "u":
                    plot.step(
                        "t", name, source=self.sources[variable], mode="after", color=_color(j), legend_label=name
                    )
                else:
                    plot.line(
                        "t", name, source=self.sources[variable], color=_color(j), legend_label=name, line_width=1.5
                    )
            self.windows[variable] = BoxAnnotation(fill_alpha=0.18, fill_color="#2ca02c", name=f"window_{variable}")
            self.harvests[variable] = BoxAnnotation(fill_alpha=0.08, fill_color="#9467bd", name=f"harvest_{variable}")
            plot.add_layout(self.windows[variable])
            plot.add_layout(self.harvests[variable])
            if variable in ("y", "u"):
                self.marks[variable] = ColumnDataSource(
                    {"t": [], **{n: [] for n in names}}, name=f"harvested_{variable}"
                )
                for name in names:
                    plot.scatter(
                        "t",
                        name,
                        source=self.marks[variable],
                        size=5,
                        color="#9467bd",
                        legend_label="targets u*_k" if variable == "u" else "y_k of the samples",
                    )
            _legend_right(plot)
            plot.add_tools(HoverTool(tooltips=[("t", "@t{0.000}")] + [(n, f"@{{{n}}}{{0.0000}}") for n in names]))
            self.plots.append(plot)
        self.update(scenario, M, m)

    def update(self, scenario: xr.Dataset, M: int, m: int) -> None:
        time = np.asarray(scenario["time"].values)
        ks = data.harvested_samples(time.size - 1, M, m)
        sid = int(scenario["scenario"].values)
        for variable, dim, kind in self.VARIABLES:
            names = [str(n) for n in scenario[dim].values]
            values = scenario[variable].transpose("time", dim).values
            self.sources[variable].data = {
                "t": _finite(time),
                **{n: _finite(values[:, j]) for j, n in enumerate(names)},
            }
            if variable in self.marks:
                self.marks[variable].data = {
                    "t": _finite(time[ks]),
                    **{n: _finite(values[ks, j]) for j, n in enumerate(names)},
                }
            self.windows[variable].update(left=float(time[0]), right=float(time[M]))
            self.harvests[variable].update(left=float(time[ks[0]]), right=float(time[ks[-1]]))
            self.titles[variable].text = f"Scenario {sid}: {kind} (optimal trajectory)"


# --------------------------------------------------------------------------- sweep


def accuracy_plot(accuracy: dict[str, dict[str, np.ndarray]], chosen_m=None):
    """Accuracies against m (mean over seeds, band min..max)."""
    plot = figure(
        height=300,
        sizing_mode="stretch_width",
        tools=TOOLS,
        title="Classifier accuracy against m (band: min..max over seeds)",
        x_axis_label="m (training samples harvested per optimal trajectory)",
        y_axis_label="accuracy [%]",
        name="accuracy_figure",
    )
    for i, (name, curve) in enumerate(accuracy.items()):
        source = ColumnDataSource(
            dict(
                m=[int(v) for v in curve["m"]],
                mean=_finite(curve["mean"]),
                low=_finite(curve["low"]),
                high=_finite(curve["high"]),
            ),
            name=f"accuracy_{name}",
        )
        label = ACCURACY_LABELS.get(name, name.replace("_", " "))
        dash = "dashed" if name.startswith("train") else "solid"
        plot.varea("m", "low", "high", source=source, fill_alpha=0.12, color=_color(i))
        plot.line("m", "mean", source=source, color=_color(i), line_dash=dash, legend_label=label, line_width=2)
        plot.scatter("m", "mean", source=source, color=_color(i), size=6, legend_label=label)
    if chosen_m is not None:
        plot.add_layout(
            BoxAnnotation(left=float(chosen_m) - 0.5, right=float(chosen_m) + 0.5, fill_alpha=0.2, fill_color="gray")
        )
    _legend_right(plot)
    plot.yaxis.formatter = NumeralTickFormatter(format="0 %")
    plot.add_tools(
        HoverTool(tooltips=[("m", "@m"), ("mean", "@mean{0.0%}"), ("min..max", "@low{0.0%} .. @high{0.0%}")])
    )
    return plot


ACCURACY_LABELS = {
    "train_accuracy": "training scenarios",
    "test_accuracy": "held-out scenarios (validation campaign)",
    "train_accuracy_by_sample": "training samples",
    "test_accuracy_by_sample": "out of bag (training samples)",
}
#: Plain names of the sweep's per-cell numbers; those in PERCENT are fractions shown in %.
VARIABLE_LABELS = {
    "recovered_ratio_of_means": "advantage recovered over the paper's nominal (ratio of means)",
    "recovered_advantage": "advantage recovered over the paper's nominal (the paper's reading)",
    "recovered_median_per_scenario": "advantage recovered, median per scenario",
    "test_accuracy": "accuracy on held-out scenarios",
    "train_accuracy": "accuracy on training scenarios",
    "test_accuracy_by_sample": "accuracy out of bag",
    "train_accuracy_by_sample": "accuracy on training samples",
    "gain_ideal": "gain of the ideal over the nominal",
    "gain_learned": "gain of the learned over the nominal",
}
PERCENT = set(VARIABLE_LABELS)


def variable_label(variable: str) -> str:
    return VARIABLE_LABELS.get(variable, variable.replace("_", " "))


def _band_name(variable: str) -> str:
    return "bootstrap 95 % interval" if variable in data.INTERVAL_VARIABLES else "min..max over seeds"


def tradeoff_curves(curve: dict, variable: str):
    """``variable`` against m, one line per M, the interval as a band."""
    percent = variable in PERCENT
    scale = 100.0 if percent else 1.0
    plot = figure(
        height=340,
        sizing_mode="stretch_width",
        tools=TOOLS,
        title=f"{variable_label(variable).capitalize()} against m (band: {_band_name(variable)})",
        x_axis_label="m (training samples harvested per optimal trajectory)",
        y_axis_label=variable_label(variable) + (" [%]" if percent else ""),
        name="tradeoff_figure",
    )
    for i, M in enumerate(curve["M"]):
        source = ColumnDataSource(
            dict(
                m=[int(v) for v in curve["m"]],
                mean=_finite(scale * np.asarray(curve["mean"][i])),
                low=_finite(scale * np.asarray(curve["low"][i])),
                high=_finite(scale * np.asarray(curve["high"][i])),
            ),
            name=f"tradeoff_M{int(M)}",
        )
        plot.varea("m", "low", "high", source=source, fill_alpha=0.15, color=_color(i))
        plot.line("m", "mean", source=source, color=_color(i), legend_label=f"M = {int(M)}", line_width=2)
        plot.scatter("m", "mean", source=source, color=_color(i), size=6, legend_label=f"M = {int(M)}")
    if variable.startswith("recovered"):  # the paper's 12 / 66 / 78 % (section IV, M = 10)
        from figures.static import PAPER_RECOVERED

        reference = ColumnDataSource(
            dict(m=list(PAPER_RECOVERED), value=[100 * v for v in PAPER_RECOVERED.values()]), name="paper_reference"
        )
        plot.scatter(
            "m",
            "value",
            source=reference,
            marker="x",
            size=12,
            line_width=3,
            color="red",
            legend_label="the paper (M = 10)",
        )
    unit = " %" if percent else ""
    plot.add_tools(
        HoverTool(
            tooltips=[
                ("m", "@m"),
                ("value", "@mean{0.0}" + unit),
                (_band_name(variable), "[@low{0.0}, @high{0.0}]" + unit),
            ]
        )
    )
    _legend_right(plot)
    return plot


def heat_map_figure(curve: dict, variable: str):
    """The (M, m) grid of ``variable``, each cell's value and interval on hover and as text."""
    ms = [str(int(v)) for v in curve["m"]]
    Ms = [str(int(v)) for v in curve["M"]]
    rows = [
        (M, m, curve["mean"][i, j], curve["low"][i, j], curve["high"][i, j])
        for i, M in enumerate(Ms)
        for j, m in enumerate(ms)
    ]
    values = np.asarray([r[2] for r in rows], dtype=float)
    percent = variable in PERCENT
    mapper = _heat_map_colours(rows, percent)
    source = ColumnDataSource(
        dict(
            M=[r[0] for r in rows],
            m=[r[1] for r in rows],
            value=_finite(values),
            low=_finite([r[3] for r in rows]),
            high=_finite([r[4] for r in rows]),
            text=[_cell_text(r[2], r[3], r[4], percent) for r in rows],
        ),
        name="heat_map",
    )
    plot = figure(
        height=max(200, 70 * len(Ms) + 110),
        sizing_mode="stretch_width",
        x_range=FactorRange(factors=ms),
        y_range=FactorRange(factors=Ms),
        tools="hover,save",
        title=f"{variable_label(variable).capitalize()} over the (M, m) grid (mean over seeds; "
        f"[{_band_name(variable)}])",
        x_axis_label="m (samples per optimal trajectory)",
        y_axis_label="M (observation window)",
        name="heat_map_figure",
        tooltips=[("M", "@M"), ("m", "@m"), ("value", "@value{0.000}"), ("interval", "[@low{0.000}, @high{0.000}]")],
    )
    plot.rect("m", "M", 1, 1, source=source, fill_color={"field": "value", "transform": mapper}, line_color="white")
    plot.text(
        "m",
        "M",
        text="text",
        source=source,
        text_align="center",
        text_baseline="middle",
        text_font_size="9pt",
        text_color="white",
    )
    bar = ColorBar(color_mapper=mapper, width=8, ticker=BasicTicker())
    if percent:
        bar.formatter = NumeralTickFormatter(format="0 %")
    plot.add_layout(bar, "right")
    return plot


def _heat_map_colours(rows: list[tuple], percent: bool) -> LinearColorMapper:
    """The colour scale spans the intervals, not just the means: two cells differ in
    colour only as much as their numbers differ beside their uncertainty.  A share's
    scale holds 0 to 100 % at least."""
    bounds = np.asarray([v for r in rows for v in r[2:5]], dtype=float)
    finite = bounds[np.isfinite(bounds)]
    low, high = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    if percent:
        low, high = min(low, 0.0), max(high, 1.0)
    return LinearColorMapper(palette=Viridis256, low=low, high=high if high > low else low + 1e-9, nan_color="#eeeeee")


def _cell_text(value, low, high, percent: bool) -> str:
    if not np.isfinite(value):
        return ""
    if percent:
        interval = f"\n[{100 * low:.0f}, {100 * high:.0f}]" if np.isfinite(low) and np.isfinite(high) else ""
        return f"{100 * value:.0f} %{interval}"
    interval = f"\n[{low:.3g}, {high:.3g}]" if np.isfinite(low) and np.isfinite(high) else ""
    return f"{value:.3g}{interval}"


def controller_costs_figure(costs: dict[str, np.ndarray], scenarios: np.ndarray):
    """Per validation scenario, the closed-loop cost of every controller."""
    plot = figure(
        height=320,
        sizing_mode="stretch_width",
        tools=TOOLS,
        title="Closed-loop cost per validation scenario",
        x_axis_label="validation scenario",
        y_axis_label="closed-loop cost J",
        name="costs_figure",
    )
    for name, values in costs.items():
        source = ColumnDataSource(
            dict(
                scenario=[int(s) for s in scenarios],
                cost=_finite(values),
                controller=[data.controller_label(name)] * len(values),
            ),
            name=f"costs_{name}",
        )
        marker = "dash" if name == "J_ideal" else "circle"
        plot.scatter(
            "scenario",
            "cost",
            source=source,
            marker=marker,
            size=9 if marker == "dash" else 6,
            color=data.controller_colour(name),
            legend_label=data.controller_label(name),
            line_width=2,
        )
    plot.add_tools(
        HoverTool(tooltips=[("controller", "@controller"), ("scenario", "@scenario"), ("J", "@cost{0.000}")])
    )
    plot.legend.click_policy = "hide"
    _legend_right(plot)
    return plot


# --------------------------------------------------------------------------- controllers


def controllers_gap_time(rows: list[dict]):
    """Mean gap to J* (bootstrap 95 % interval as a vertical bar) against the on-line
    time per control step (median, the bar to the p99), log time axis, one colour per
    controller. Source ``controllers_gap_time``."""
    timed = [r for r in rows if r["median_s"] is not None and np.isfinite(r["median_s"])]
    source = ColumnDataSource(
        dict(
            controller=[r["controller"] for r in timed],
            median_s=_finite([r["median_s"] for r in timed]),
            p99_s=_finite([r["p99_s"] for r in timed]),
            gap=_finite([100 * r["gap"] for r in timed]),
            low=_finite([100 * r["gap_low"] for r in timed]),
            high=_finite([100 * r["gap_high"] for r in timed]),
            colour=[r["colour"] for r in timed],
        ),
        name="controllers_gap_time",
    )
    plot = figure(
        height=380,
        sizing_mode="stretch_width",
        x_axis_type="log",
        tools=TOOLS,
        title="Closed-loop cost against on-line computation (bars: bootstrap 95 % interval of the mean gap; "
        "horizontal: median to p99 time)",
        x_axis_label="on-line wall time per control step [s] (log scale)",
        y_axis_label="mean gap to J*: (J - J*) / |J*| [%]",
        name="controllers_gap_time_figure",
    )
    items = []
    for i, row in enumerate(timed):
        view = ColumnDataSource({k: [v[i]] for k, v in source.data.items()})
        # GlyphRenderer[Any]: bokeh's stubs type LegendItem's list invariantly in the glyph.
        renderers: list[GlyphRenderer[Any]] = [
            plot.segment("median_s", "low", "median_s", "high", source=view, color=row["colour"], line_width=2),
            plot.segment("median_s", "gap", "p99_s", "gap", source=view, color=row["colour"], line_width=1),
            plot.scatter("median_s", "gap", source=view, color=row["colour"], size=10),
        ]
        items.append(LegendItem(label=row["controller"], renderers=renderers))
    plot.add_layout(Span(location=0.0, dimension="width", line_color="gray", line_dash="dashed"))
    target = plot.scatter("median_s", "gap", source=source, alpha=0.0, size=12)  # what the hover reads
    plot.add_tools(
        HoverTool(
            renderers=[target],
            tooltips=[
                ("controller", "@controller"),
                ("mean gap to J*", "@gap{0.00} %"),
                ("bootstrap 95 % interval", "[@low{0.00}, @high{0.00}] %"),
                ("time per step, median / p99", "@median_s{0.000e0} s / @p99_s{0.000e0} s"),
            ],
        )
    )
    legend = Legend(items=items, label_text_font_size="8pt", click_policy="hide")
    plot.add_layout(legend, "right")
    return plot


def scenario_gaps_figure(gaps: dict[str, np.ndarray], scenarios: np.ndarray, selected: int | None = None):
    """Gap to J* per validation scenario and controller; a tap on a point chooses its
    scenario. Returns the figure and its source ``scenario_gaps`` (one row per point)."""
    names = list(gaps)
    rows = [(int(s), name, float(gaps[name][j])) for name in names for j, s in enumerate(scenarios)]
    source = ColumnDataSource(
        dict(
            scenario=[r[0] for r in rows],
            controller=[r[1] for r in rows],
            gap=_finite([100 * r[2] for r in rows]),
            colour=[data.controller_colour(r[1]) for r in rows],
        ),
        name="scenario_gaps",
    )
    plot = figure(
        height=320,
        sizing_mode="stretch_width",
        tools=TOOLS,
        title="Gap to J* per validation scenario: tap a point to draw that scenario's closed loops",
        x_axis_label="validation scenario",
        y_axis_label="gap to J*: (J - J*) / |J*| [%]",
        name="scenario_gaps_figure",
    )
    renderer = plot.scatter(
        "scenario",
        "gap",
        source=source,
        color="colour",
        size=7,
        alpha=0.8,
        selection_color="colour",
        nonselection_alpha=0.35,
        line_color="colour",
    )
    if selected is not None:
        plot.add_layout(
            BoxAnnotation(left=selected - 0.5, right=selected + 0.5, fill_alpha=0.12, fill_color="gray", name="chosen")
        )
    items = []
    for name in names:  # legend entries by colour: one invisible glyph per controller
        marker: GlyphRenderer[Any] = plot.scatter([], [], color=data.controller_colour(name), size=7)
        items.append(LegendItem(label=name, renderers=[marker]))
    plot.add_layout(Legend(items=items, label_text_font_size="8pt"), "right")
    plot.add_tools(
        TapTool(renderers=[renderer]),
        HoverTool(
            renderers=[renderer],
            tooltips=[("scenario", "@scenario"), ("controller", "@controller"), ("gap to J*", "@gap{0.00} %")],
        ),
    )
    return plot, source


KINDS = {"y": "output", "u": "input", "x": "state"}


class ClosedLoopFigures:
    """One validation scenario's closed loop under every controller: each output, input
    and state over time, one line per controller (its cost J in the legend), the ideal
    replay (the optimum under the true w) black and dashed, the input bounds drawn and
    the optimum's switching times marked. Sources ``closed_loop_<var>_<name>``, columns
    ``t`` and one per controller; :meth:`update` replaces their data."""

    VARIABLES = (("y", "output"), ("u", "input"), ("x", "state"))

    def __init__(self, loop: xr.Dataset, plant=None, ideal: str | None = None):
        self.plant, self.ideal = plant, ideal
        self.controllers = [str(c) for c in loop["controller"].values]
        self.sources: dict[str, ColumnDataSource] = {}
        self.legend_items: dict[str, list[LegendItem]] = {}  # each plot's, in controller order
        self.plots: list[figure] = []
        self.switches: list[Span] = []
        for variable, dim in self.VARIABLES:
            for component in [str(n) for n in loop[dim].values]:
                key = f"{variable}_{component}"
                source = ColumnDataSource({"t": [], **{c: [] for c in self.controllers}}, name=f"closed_loop_{key}")
                plot = figure(
                    height=230,
                    sizing_mode="stretch_width",
                    tools=TOOLS,
                    title=f"{KINDS[variable]}: {data.display_name(plant, component)}",
                    x_axis_label=data.axis_label(plant, "time"),
                    y_axis_label=data.axis_label(plant, component),
                    name=f"closed_loop_{key}_figure",
                )
                if self.plots:
                    plot.x_range = self.plots[0].x_range  # linked in time
                items: list[LegendItem] = []
                for controller in self.controllers:
                    colour = data.controller_colour(controller)
                    style: dict[str, Any] = dict(color=colour, line_width=2.0 if controller == ideal else 1.4)
                    if controller == ideal:
                        style["line_dash"] = "dashed"
                    glyph: GlyphRenderer[Any] = (
                        plot.step("t", controller, source=source, mode="after", **style)
                        if variable == "u"
                        else plot.line("t", controller, source=source, **style)
                    )
                    items.append(LegendItem(label=controller, renderers=[glyph]))
                if variable == "u" and plant is not None:
                    j = plant.input_names.index(component) if component in plant.input_names else None
                    if j is not None:
                        for bound, label in ((plant.input_lower[j], "lower"), (plant.input_upper[j], "upper")):
                            plot.add_layout(
                                Span(
                                    location=float(bound),
                                    dimension="width",
                                    line_color="#555555",
                                    line_dash="dotted",
                                    line_width=1.5,
                                    name=f"input_bound_{label}_{component}",
                                )
                            )
                legend = Legend(items=items, label_text_font_size="8pt", click_policy="hide")
                plot.add_layout(legend, "right")
                plot.add_tools(HoverTool(tooltips=[("t", "@t{0.000}")], mode="vline"))
                self.sources[key], self.legend_items[key] = source, items
                self.plots.append(plot)
        self.update(loop)

    def update(self, loop: xr.Dataset) -> None:
        time = np.asarray(loop["time"].values, dtype=float)
        costs = {str(c): float(v) for c, v in zip(loop["controller"].values, loop["cost"].values, strict=True)}
        for variable, dim in self.VARIABLES:
            values = loop[variable].transpose("controller", "time", dim)
            for j, component in enumerate(str(n) for n in loop[dim].values):
                key = f"{variable}_{component}"
                self.sources[key].data = {
                    "t": _finite(time),
                    **{c: _finite(values.values[i, :, j]) for i, c in enumerate(self.controllers)},
                }
                for item, controller in zip(self.legend_items[key], self.controllers, strict=True):
                    item.label = {"value": f"{controller}: J = {costs[controller]:.4g}"}
        ideal = self.ideal if self.ideal in self.controllers else None
        times = (
            data.switching_times(time, loop["u"].sel(controller=ideal).transpose("time", "input").values, self.plant)
            if ideal
            else np.empty(0)
        )
        for span in self.switches:
            span.visible = False
        shown = times[:40]  # a chattering optimum would hide the trajectories under its marks
        while len(self.switches) < len(shown) * len(self.plots):
            span = Span(dimension="height", line_color="#999999", line_dash="dashdot", line_width=1, name="switch")
            self.plots[len(self.switches) % len(self.plots)].add_layout(span)
            self.switches.append(span)
        for i, t in enumerate(shown):
            for p in range(len(self.plots)):
                span = self.switches[i * len(self.plots) + p]
                span.location, span.visible = float(t), True
        self.switching_times = times
