"""Matplotlib figures shared by the reproduce report (PNG files) and the dashboard.

Every function returns a :class:`matplotlib.figure.Figure` on the Agg canvas (no
pyplot, so nothing global is kept and it runs in a worker or a server thread); the
report saves it, the dashboard shows it in a ``pn.pane.Matplotlib``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import xarray as xr
from matplotlib.figure import Figure

from figures import data

#: The paper's recovered advantage (section IV) at the m it reports.
PAPER_RECOVERED = {10: 0.12, 50: 0.66, 200: 0.78}
#: Above this many scenarios the dispersion figure jitters only the first ones.
MAX_JITTER_POINTS = 5_000


def save_png(figure: Figure, path: Path) -> str:
    """Write ``figure`` as the reports' PNG; returns its file name (the Markdown link)."""
    if figure.get_layout_engine() is None:  # a figure that lays itself out keeps its engine
        figure.tight_layout()
    figure.savefig(path, dpi=110)
    return Path(path).name


def _empty(axis, text: str) -> None:
    axis.text(0.5, 0.5, text, ha="center", va="center", transform=axis.transAxes, color="0.4")
    axis.set_xticks([])
    axis.set_yticks([])


# --------------------------------------------------------------------------- campaign


def parameter_dispersion(ds: xr.Dataset, title: str = "Parameter dispersion of the training campaign") -> Figure:
    ratios = data.parameter_ratios(ds).transpose("scenario", "param").values
    names = [str(n) for n in ds["param"].values]
    figure = Figure(figsize=(6, 3.2))
    axis = figure.subplots()
    axis.boxplot(ratios, tick_labels=names)
    shown = ratios[:MAX_JITTER_POINTS]
    for j in range(ratios.shape[1]):
        axis.scatter(
            np.full(len(shown), j + 1) + np.random.default_rng(j).uniform(-0.15, 0.15, len(shown)),
            shown[:, j],
            s=4,
            alpha=0.4,
        )
    axis.axhline(1.0, color="gray", lw=0.8)
    axis.set_ylabel("w / w0")
    axis.set_title(f"{title} ({len(ratios)} scenarios)")
    return figure


def solve_time_cdf(ds: xr.Dataset) -> Figure:
    times = data.solve_times(ds)
    figure = Figure(figsize=(6, 3.2))
    axis = figure.subplots()
    if times.size == 0:
        _empty(axis, "no scenario solved yet")
        axis.set_title("Cumulative histogram of solve times")
        return figure
    axis.step(times, np.arange(1, len(times) + 1) / len(times), where="post")
    axis.set_xlabel(f"{data.solver_name(ds)} wall time per OCP [s]")
    axis.set_ylabel("fraction of solves")
    axis.set_title(f"Cumulative histogram of solve times (median {np.median(times):.2f} s)")
    axis.grid(alpha=0.3)
    return figure


def optimal_input_histogram(ds: xr.Dataset, max_scenarios: int | None = None) -> Figure:
    """Histogram of the optimal inputs of the solved scenarios (the first
    ``max_scenarios`` of them; all when None)."""
    samples = data.input_samples(ds, max_scenarios)
    n_solved = min(data.solved_scenarios(ds).size, max_scenarios or np.inf)
    figure = Figure(figsize=(6, 3.2 if len(samples) == 1 else 2.6 * len(samples)))
    axes = np.atleast_1d(figure.subplots(len(samples), 1))
    for axis, (name, u) in zip(axes, samples.items(), strict=True):
        if u.size == 0:
            _empty(axis, "no scenario solved yet")
            continue
        axis.hist(u, bins=60)
        axis.set_yscale("log")
        axis.set_xlabel("optimal input u*" if len(samples) == 1 else f"optimal input {name}")
        axis.set_ylabel("count (log)")
    total = sum(u.size for u in samples.values())
    axes[0].set_title(f"Optimal inputs of {int(n_solved)} trajectories ({total} values)")
    return figure


def iteration_histogram(ds: xr.Dataset) -> Figure:
    counts = data.iterations(ds)
    figure = Figure(figsize=(6, 3.0))
    axis = figure.subplots()
    if counts.size == 0:
        _empty(axis, "no scenario attempted yet")
    else:
        axis.hist(counts, bins=min(40, max(5, int(np.ptp(counts)) + 1)), color="tab:green")
        axis.set_xlabel("solver iterations per scenario (all attempts)")
        axis.set_ylabel("scenarios")
        axis.grid(alpha=0.3)
    axis.set_title(
        f"Iterations ({counts.size} attempted scenarios, median "
        f"{np.median(counts) if counts.size else float('nan'):.0f})"
    )
    return figure


def trajectories(ds: xr.Dataset, n: int = data.N_TRAJECTORIES) -> Figure:
    """Outputs and inputs of the first ``n`` solved scenarios (only those are read)."""
    ids = data.trajectory_scenarios(ds, n)
    outputs = [str(v) for v in ds["output"].values]
    inputs = [str(v) for v in ds["input"].values]
    figure = Figure(figsize=(6.0, 2.3 * (len(outputs) + len(inputs))), layout="constrained")
    axes = np.atleast_1d(figure.subplots(len(outputs) + len(inputs), 1))
    time = np.asarray(ds["time"].values)
    if ids.size:
        y = ds["y"].sel(scenario=ids).transpose("scenario", "time", "output").values
        u = ds["u"].sel(scenario=ids).transpose("scenario", "time", "input").values
    for row, name in enumerate(outputs + inputs):
        axis = axes[row]
        if ids.size == 0:
            _empty(axis, "no scenario solved yet")
        elif row < len(outputs):
            for i, sid in enumerate(ids):
                axis.plot(time, y[i, :, row], label=f"scenario {sid}")
        else:
            for i, sid in enumerate(ids):
                axis.step(time, u[i, :, row - len(outputs)], where="post", label=f"scenario {sid}")
        kind = "y" if row < len(outputs) else "u"
        axis.set_ylabel(f"{kind}: {name}")
        axis.grid(alpha=0.3)
    axes[-1].set_xlabel("time")
    if ids.size:
        axes[0].legend(fontsize="small", loc="best")
    axes[0].set_title(f"optimal trajectories of {ids.size} solved scenarios")
    return figure


# --------------------------------------------------------------------------- learning


def _draw_confusion(axis, matrix: np.ndarray, title: str, fontsize=9, labels=None) -> None:
    axis.imshow(matrix, cmap="Blues")
    for (i, j), value in np.ndenumerate(matrix):
        axis.text(j, i, f"{int(value)}", ha="center", va="center", fontsize=8)
    labels = labels or [str(c) for c in range(1, matrix.shape[0] + 1)]
    axis.set_xticks(range(len(labels)), labels, fontsize=7)
    axis.set_yticks(range(len(labels)), labels, fontsize=7)
    axis.set_title(title, fontsize=fontsize)
    axis.set_xlabel("predicted class")
    axis.set_ylabel("true class")


def confusion_matrices(records: dict[int, dict], split: str = "by_scenario") -> Figure:
    """``records``: m -> sweep record with ``confusion``; one row of train/test per m."""
    ms = sorted(records)
    figure = Figure(figsize=(6, 2.6 * len(ms)))
    axes = figure.subplots(len(ms), 2, squeeze=False)
    for row, m in enumerate(ms):
        for col, side in enumerate(("train", "test")):
            matrix = np.asarray(records[m]["confusion"][split][side], dtype=float)
            _draw_confusion(axes[row, col], matrix, f"m = {m}, {side} ({split}): {data.accuracy_of(matrix):.1%}")
    return figure


def cell_confusion(record: dict, plant=None) -> Figure:
    """One cell's confusion matrices: train and test (columns), by scenario and by sample
    (rows, where the record has them); classes named from the plant's input bins, the
    held-out set by how it was estimated (out of bag, validation campaign)."""
    splits = [s for s in ("by_scenario", "by_sample") if s in record.get("confusion", {})]
    figure = Figure(figsize=(6, 2.8 * max(len(splits), 1)), layout="constrained")
    axes = figure.subplots(max(len(splits), 1), 2, squeeze=False)
    if not splits:
        for axis in axes.ravel():
            _empty(axis, "no confusion matrix (a regressor, or no record)")
        return figure
    estimates = record.get("score_estimates", {})
    for row, split in enumerate(splits):
        for col, side in enumerate(("train", "test")):
            matrix = data.confusion(record, split, side)
            if matrix is None:
                _empty(axes[row, col], f"no {side} confusion matrix {split.replace('_', ' ')}")
                continue
            label = split.replace("_", " ")
            shown = estimates.get(split, side) if side == "test" else "training samples"
            _draw_confusion(
                axes[row, col],
                matrix,
                f"{side} ({shown}), {label}: {data.accuracy_of(matrix):.1%}",
                fontsize=8,
                labels=data.class_labels(plant, matrix.shape[0]),
            )
    cell = record["cell"]
    figure.suptitle(
        f"M = {cell['M']}, m = {cell['m']}, n_q = {cell['n_q']}, {cell['learner']}, seed {cell['seed']}", fontsize=9
    )
    return figure


# --------------------------------------------------------------------------- closed loop


def closed_loop_comparison(results: xr.Dataset, paper: bool = True) -> Figure:
    """Mean closed-loop costs per m (left) and the recovered advantage (right), with the
    paper's values where ``paper`` (its reactor only).

    Costs rather than per-scenario gains on the left: a gain divides by |J_nom|, which
    explodes when a poor nominal controller ends near J = 0.
    """
    cells = results.isel(M=0, n_q=0, learner=0)
    ms = cells["m"].values
    mean = cells.mean("seed")
    figure = Figure(figsize=(9, 3.4))
    costs, recovered = figure.subplots(1, 2)
    costs.plot(ms, mean["J_nominal"].mean("validation_scenario"), "o-", label="nominal controller")
    costs.plot(ms, mean["J_learned"].mean("validation_scenario"), "s-", label="learned controller")
    costs.plot(ms, mean["J_ideal"].mean("validation_scenario"), "k--", label="ideal J* (w known)")
    costs.set_xlabel("m (receding moves per NLP)")
    costs.set_ylabel("mean closed-loop cost J")
    costs.legend(fontsize=8)
    costs.grid(alpha=0.3)
    recovered.plot(ms, 100 * mean["recovered_advantage"], "s-", label="paper reading")
    recovered.fill_between(ms, 100 * mean["recovered_advantage_low"], 100 * mean["recovered_advantage_high"], alpha=0.2)
    recovered.plot(ms, 100 * mean["recovered_ratio_of_means"], "^-", label="ratio of means")
    if paper:
        for m, value in PAPER_RECOVERED.items():
            recovered.plot(m, 100 * value, "rx", ms=8)
        recovered.plot([], [], "rx", label="paper")
    recovered.set_xlabel("m (receding moves per NLP)")
    recovered.set_ylabel("recovered advantage [%]")
    recovered.legend(fontsize=8)
    recovered.grid(alpha=0.3)
    figure.suptitle("Closed loop on the validation cloud")
    return figure


def gap_distributions(costs: dict[str, np.ndarray]) -> Figure:
    """Box plots (with every scenario as a point) of (J - J*)/|J*| per controller."""
    gaps = data.gaps_to_ideal(costs)
    figure = Figure(figsize=(6, 3.2), layout="constrained")
    axis = figure.subplots()
    names = list(gaps)
    values = [100 * gaps[n][np.isfinite(gaps[n])] for n in names]
    axis.boxplot(values, tick_labels=[data.controller_label(n) for n in names], orientation="horizontal")
    for j, v in enumerate(values):
        axis.scatter(v, np.full(v.size, j + 1) + np.random.default_rng(j).uniform(-0.15, 0.15, v.size), s=6, alpha=0.5)
    axis.axvline(0.0, color="gray", lw=0.8)
    finite = np.concatenate(values) if values else np.empty(0)
    if finite.size and np.max(np.abs(finite)) > 200:  # a J* near 0 makes gaps explode
        axis.set_xscale("symlog", linthresh=10)
    axis.set_xlabel("gap to J*: (J - J*) / |J*| [%] per validation scenario")
    axis.set_title(f"Gap to the ideal cost ({len(costs['J_ideal'])} scenarios)")
    axis.tick_params(axis="y", labelsize=8)
    return figure


def controllers_comparison(comparisons: dict, step_times: dict, headline: str) -> Figure:
    """Every controller of one comparison (closed_loop.metrics.compare_controllers): mean gap
    to J* (left), recovered advantage over ``headline`` (middle), each with its 95 %
    interval, and wall time per control step (right: median bar, p99 tick, mean diamond, log scale)."""
    names = list(comparisons)
    rows = np.arange(len(names))[::-1]  # the first controller on top, as in the table
    figure = Figure(figsize=(11, 0.45 * len(names) + 1.6), layout="constrained")
    gap_axis, advantage_axis, time_axis = figure.subplots(1, 3, sharey=True)

    def interval_bars(axis, values, lows, highs, colour):
        values, lows, highs = (100 * np.asarray(v, dtype=float) for v in (values, lows, highs))
        axis.barh(rows, values, color=colour, alpha=0.7)
        axis.errorbar(values, rows, xerr=[values - lows, highs - values], fmt="none", ecolor="k", capsize=3)
        axis.axvline(0.0, color="gray", lw=0.8)
        axis.grid(axis="x", alpha=0.3)

    colours = [data.controller_colour(n) for n in names]  # one colour per controller, as in the dashboard
    gaps = [comparisons[n].gap for n in names]
    interval_bars(gap_axis, [g.mean for g in gaps], [g.ci[0] for g in gaps], [g.ci[1] for g in gaps], colours)
    if max(abs(v) for g in gaps for v in g.ci) > 10:  # gaps beyond 1000 % of |J*| would flatten the others
        gap_axis.set_xscale("symlog", linthresh=100)
    gap_axis.set_xlabel("mean gap to J*: (J - J*) / |J*| [%]")
    gap_axis.set_yticks(rows, names, fontsize=8)
    advantages = [comparisons[n].advantages.get(headline) for n in names]
    shown = [a.ratio_of_means if a else np.nan for a in advantages]
    interval_bars(
        advantage_axis,
        shown,
        [a.ci[0] if a else np.nan for a in advantages],
        [a.ci[1] if a else np.nan for a in advantages],
        colours,
    )
    for row, advantage in zip(rows, advantages, strict=True):
        if advantage is None:
            advantage_axis.text(0.0, row, " (baseline)", va="center", fontsize=8, color="0.3")
    advantage_axis.axvline(100.0, color="gray", lw=0.8, ls="--")
    extent = np.nanmax(np.abs([100 * v for a in advantages if a for v in (a.ratio_of_means, *a.ci)] or [0.0]))
    if extent > 1000:  # a controller far worse than the replay would flatten every other bar
        advantage_axis.set_xscale("symlog", linthresh=100)
    advantage_axis.set_xlabel(f"advantage recovered over {headline} [%]")
    timed = [n for n in names if n in step_times]
    time_rows = [rows[names.index(n)] for n in timed]
    time_axis.barh(
        time_rows,
        [step_times[n]["median_s"] for n in timed],
        color=[data.controller_colour(n) for n in timed],
        alpha=0.7,
        label="median",
    )
    time_axis.plot([step_times[n]["p99_s"] for n in timed], time_rows, "k|", ms=12, label="p99")
    time_axis.plot([step_times[n]["mean_s"] for n in timed], time_rows, "kD", ms=4, label="mean")
    time_axis.set_xscale("log")
    time_axis.set_xlabel("wall time per control step [s]")
    time_axis.legend(fontsize=8, loc="lower right")
    time_axis.grid(axis="x", alpha=0.3)
    n = next(iter(comparisons.values())).gap.n_scenarios if comparisons else 0
    figure.suptitle(f"Every controller on the validation cloud ({n} scenarios; intervals: paired bootstrap 95 %)")
    return figure


# --------------------------------------------------------------------------- aggregation


def aggregation_gap(rows: list[dict]) -> Figure:
    """The aggregate report's mean gap to J* against the round (rows of
    tasks.aggregate_report.pooled_rounds), with the nominal replay's band."""
    rounds = [row["round"] for row in rows]
    gap = np.array([row["gap"] for row in rows]) * 100
    low = np.array([row["gap_ci"][0] for row in rows]) * 100
    high = np.array([row["gap_ci"][1] for row in rows]) * 100
    figure = Figure(figsize=(6.4, 4.0))
    axis = figure.subplots()
    axis.fill_between(rounds, low, high, alpha=0.25, label="learned feedback, 95 % CI")
    axis.plot(rounds, gap, marker="o", label="learned output feedback (mean over seeds)")
    replay = rows[0]["replay_gap"] * 100
    axis.axhspan(rows[0]["replay_gap_ci"][0] * 100, rows[0]["replay_gap_ci"][1] * 100, color="grey", alpha=0.2)
    axis.axhline(replay, color="grey", linestyle="--", label="nominal open-loop replay (knows x0)")
    axis.set_xlabel("aggregation round (0: the paper's learner)")
    axis.set_ylabel("mean gap to J*, (J - J*) / |J*| [%]")
    axis.set_xticks(rounds)
    axis.set_ylim(bottom=0)
    axis.legend(fontsize=8)
    axis.grid(alpha=0.3)
    return figure


def gap_against_time(rows: list[dict], statistic: str = "median") -> Figure:
    """Mean gap to J* (bootstrap 95 % interval, vertical) against the on-line wall time
    per control step (``statistic``'s marker, ``median`` or ``mean``, line to the p99;
    log axis), one colour per controller, legend outside the axes (rows:
    closed_loop.metrics.controller_rows as figures.data colours them).  The mean is the
    honest marker for an NMPC that re-solves every K steps: its median step only reads
    the plan."""
    key = f"{statistic}_s"
    timed = [r for r in rows if r.get(key) is not None and np.isfinite(r[key]) and r[key] > 0]
    figure = Figure(figsize=(9, 4.2), layout="constrained")
    axis = figure.subplots()
    for r in timed:
        gap, low, high = (100 * r[k] for k in ("gap", "gap_low", "gap_high"))
        axis.errorbar(
            r[key],
            gap,
            yerr=[[gap - low], [high - gap]],
            fmt="o",
            color=r["colour"],
            capsize=4,
            ms=7,
            label=r["controller"],
        )
        if np.isfinite(r["p99_s"]):
            axis.plot([r[key], r["p99_s"]], [gap, gap], color=r["colour"], lw=1)
            axis.plot(r["p99_s"], gap, "|", color=r["colour"], ms=10)
    axis.set_xscale("log")
    axis.axhline(0.0, color="gray", lw=0.8, ls="--")
    extent = max([abs(100 * r[k]) for r in timed for k in ("gap_low", "gap_high")] or [0.0])
    if extent > 1000:  # a far-off controller would flatten the others
        axis.set_yscale("symlog", linthresh=100)
    axis.set_xlabel(f"on-line wall time per control step [s], log scale (marker: {statistic}, tick: p99)")
    axis.set_ylabel("mean gap to J*: (J - J*) / |J*| [%]")
    n = timed[0]["n"] if timed else 0
    axis.set_title(f"Gap to J* against on-line time per step ({n} scenarios; bootstrap 95 % intervals)", fontsize=10)
    axis.grid(alpha=0.3, which="both")
    axis.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    return figure
