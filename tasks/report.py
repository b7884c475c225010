"""The reproduce report: the paper's figures and comparison table from stores and results.

The figures are drawn by ``figures.static`` (the dashboard draws the same ones); this
module saves them as PNG files and writes the markdown table.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import xarray as xr

from closed_loop.baselines import REPLAY, NmpcSettings
from closed_loop.metrics import (
    bootstrap_indices,
    compare_controllers,
    comparison_table,
    controller_rows_markdown,
    gap_to_ideal,
    recovered_advantage,
)
from figures import data, static
from figures.static import PAPER_RECOVERED

_save = static.save_png


def parameter_dispersion(train: xr.Dataset, path: Path) -> str:
    return _save(static.parameter_dispersion(train), path)


def solve_time_cdf(train: xr.Dataset, path: Path) -> str:
    return _save(static.solve_time_cdf(train), path)


def optimal_input_histogram(train: xr.Dataset, path: Path) -> str:
    return _save(static.optimal_input_histogram(train), path)


def confusion_matrices(records: dict[int, dict], path: Path, split: str = "by_scenario") -> str:
    """``records``: m -> sweep record with ``confusion``; one row of train/test per m."""
    return _save(static.confusion_matrices(records, split), path)


def closed_loop_comparison(results: xr.Dataset, path: Path, paper: bool = True) -> str:
    """Mean closed-loop costs per m (left) and the recovered advantage (right); ``paper``:
    with the paper's values (its reactor only)."""
    return _save(static.closed_loop_comparison(results, paper), path)


def comparison_rows(results: xr.Dataset) -> list[dict]:
    """The paper's section IV table: one row per m (mean over forest seeds)."""
    cells = results.isel(M=0, n_q=0, learner=0)
    rows = []
    for m in cells["m"].values:
        cell = cells.sel(m=m)
        rows.append(
            {
                "m": int(m),
                "samples": int(cell["n_samples"].mean()),
                "gain_ideal": float(cell["gain_ideal"].mean()),
                "gain_learned": float(cell["gain_learned"].mean()),
                "recovered_advantage": float(cell["recovered_advantage"].mean()),
                "ci": (float(cell["recovered_advantage_low"].mean()), float(cell["recovered_advantage_high"].mean())),
                "ratio_of_means": float(cell["recovered_ratio_of_means"].mean()),
                "ratio_ci": (
                    float(cell["recovered_ratio_of_means_low"].mean()),
                    float(cell["recovered_ratio_of_means_high"].mean()),
                ),
                "median_per_scenario": float(cell["recovered_median_per_scenario"].mean()),
                "test_accuracy": float(cell["test_accuracy"].mean()),
                "test_accuracy_by_sample": float(cell["test_accuracy_by_sample"].mean()),
                "beats": int(cell["learned_beats_ideal"].sum()),
            }
        )
    return rows


def _share(value: float) -> str:
    return "–" if not np.isfinite(value) else f"{value:.1%}"


def comparison_markdown(rows: list[dict], paper: bool = True) -> str:
    """The table; ``paper``: with the paper's recovered advantage beside each m (its
    reactor only; another plant's table has no such column).  A regressor's accuracies
    (none) show as a dash."""
    lines = [
        "| m | samples | ideal gain | learned gain | recovered (paper reading) [95 % CI] | "
        + ("paper | " if paper else "")
        + "ratio of means [95 % CI] | median per scenario | test acc. by scenario / by sample | beats J* |",
        "|---:|---:|---:|---:|---|" + ("---:|" if paper else "") + "---:|---:|---|---:|",
    ]
    for row in rows:
        published = PAPER_RECOVERED.get(row["m"])
        paper_cell = ("" if published is None else f"{published:.0%}") + " | " if paper else ""
        lines.append(
            f"| {row['m']} | {row['samples']} | {row['gain_ideal']:.1%} | {row['gain_learned']:.1%} | "
            f"{row['recovered_advantage']:.1%} [{row['ci'][0]:.1%}, {row['ci'][1]:.1%}] | "
            f"{paper_cell}{row['ratio_of_means']:.1%} "
            f"[{row['ratio_ci'][0]:.1%}, {row['ratio_ci'][1]:.1%}] | "
            f"{row['median_per_scenario']:.1%} | {_share(row['test_accuracy'])} / "
            f"{_share(row['test_accuracy_by_sample'])} | "
            f"{row['beats']} |"
        )
    return "\n".join(lines)


def comparison_notes(rows: list[dict]) -> list[str]:
    """One line for each figure of the table that would surprise without it."""
    notes = [
        "Each m's ideal and learned gains are measured against that m's own nominal controller, so the ideal "
        "gain changes with m; the replay section below measures against one baseline, the nominal replay."
    ]
    for row in rows:
        if row["test_accuracy"] == 1.0 and abs(row["gain_learned"]) < 5e-4:  # shown as 0.0 %
            notes.append(
                f"m = {row['m']}: 100 % test accuracy with a 0.0 % gain: the learner predicts what the nominal "
                "controller does at every sample (a constant learner), so its closed loop is the nominal one."
            )
    return notes


def baselines_markdown(results: xr.Dataset, j_replay: np.ndarray) -> str:
    """Issue 8's table: every controller of the sweep beside the nominal open-loop
    replay, on the metrics of :mod:`closed_loop.metrics` (gap to J* with its interval,
    advantage over the replay, ties).  A learned or the paper's nominal controller's
    per-scenario cost is its mean over the forest seeds.  Scenarios where the replay
    has no cost (a failed nominal solve) are left out, and counted."""
    cells = results.isel(M=0, n_q=0, learner=0)
    j_star = cells["J_ideal"].isel(m=0, seed=0).values
    j_replay = np.asarray(j_replay, dtype=float)
    usable = np.isfinite(j_star) & np.isfinite(j_replay)
    costs, knows = {REPLAY: j_replay[usable]}, {REPLAY: "outputs + x0"}
    for kind, variable in (("learned", "J_learned"), ("paper's nominal", "J_nominal")):
        for m in cells["m"].values:
            name = f"{kind}, m = {int(m)}"
            costs[name] = cells[variable].sel(m=m).mean("seed").values[usable]
            knows[name] = "outputs only"
    comparisons = compare_controllers(costs, j_star[usable], baselines=[REPLAY])
    table = comparison_table(comparisons, j_star[usable], headline=REPLAY, knows=knows)
    left_out = int((~usable).sum())
    note = f" {left_out} scenario(s) without a replay cost are left out." if left_out else ""
    return table + ("\n" + note.strip() if note else "")


def controller_comparisons(baselines: xr.Dataset) -> tuple[dict, np.ndarray, dict, dict]:
    """The baselines stage's Dataset (storage.baselines) on the metrics of
    closed_loop.metrics: ``(comparisons, J*, knows, step_times)``, every controller against
    the nominal replay and the paper's nominal learner (the dashboard reads the same)."""
    return data.controller_comparisons(baselines)


def controllers_markdown(baselines: xr.Dataset) -> str:
    """One table of every controller (the rows the dashboard's Controllers view shows):
    what it knows, mean gap to J* [95 % CI], advantage recovered over the nominal replay
    [95 % CI], time per control step; then the NMPCs' failed solves and estimates."""
    comparisons, j_star, knows, step_times = controller_comparisons(baselines)
    settings = NmpcSettings.among(json.loads(baselines.attrs["context"])["settings"])
    state, output = settings.nmpc_names()
    total = baselines[["failed_solves", "failed_estimates"]].sum("validation_scenario")
    solves = ", ".join(f"{name} {int(total['failed_solves'].sel(controller=name))}" for name in (state, output))
    estimates = int(total["failed_estimates"].sel(controller=output))
    attempts = j_star.size * -(-baselines.sizes["step"] // settings.every)  # one estimate per re-solve
    return "\n".join(
        [
            controller_rows_markdown(
                data.comparison_rows(comparisons, knows, step_times), j_star_mean=float(j_star.mean()), headline=REPLAY
            ),
            "",
            f"Failed NMPC solves (the previous plan kept): {solves}; estimates IPOPT did not call converged "
            f"(used anyway): {estimates} of {attempts}.",
            "",
            *learned_verdict(baselines, comparisons, output, step_times),
            *dropout_markdown(baselines),
        ]
    )


def dropout_markdown(baselines: xr.Dataset) -> list[str]:
    """Every controller that reads outputs, run again with readings lost at the stage's
    ``dropout_rate`` (storage.baselines): its gap to J* beside its gap on exact readings."""
    if "cost_under_dropout" not in baselines:
        return []
    rate = float(baselines.attrs["dropout_rate"])
    j_star = baselines["J_ideal"].values
    indices = bootstrap_indices(j_star.size)
    steps = j_star.size * baselines.sizes["step"]
    lines = [
        "",
        f"### Every controller with {rate:.0%} of its readings lost",
        "",
        f"Each reading is lost with probability {rate:g}, independently (scenario i's losses drawn from "
        "(seed, i)); where one is lost, a controller that reads outputs applies its last input again and "
        "sees the last good reading in its place; the first reading of each loop is good. The replays, the "
        "state NMPC and the oracle read no output: unchanged, not listed.",
        "",
        "| controller | readings lost (held) | mean J | gap to J* [95 % CI] | on exact readings | change |",
        "|---|---|---|---|---|---|",
    ]
    for name in baselines["controller"].values:
        faulty = baselines["cost_under_dropout"].sel(controller=name).values
        if np.isnan(faulty).all():
            continue
        gap = gap_to_ideal(faulty, j_star, indices=indices)
        exact = gap_to_ideal(baselines["cost"].sel(controller=name).values, j_star, indices=indices)
        held = int(baselines["held_steps"].sel(controller=name).sum())
        lines.append(
            f"| {name} | {held} of {steps} | {faulty.mean():.3f} | {gap.mean:.2%} [{gap.ci[0]:.2%}, "
            f"{gap.ci[1]:.2%}] | {exact.mean:.2%} | {gap.mean - exact.mean:+.2%} |"
        )
    return lines


def learned_verdict(baselines: xr.Dataset, comparisons: dict, output_nmpc: str, step_times: dict) -> list[str]:
    """Whether the learned feedback beats the nominal replay (its advantage in
    ``comparisons``) and the CE output NMPC on mean cost (paired bootstrap 95 % interval
    of the difference of means), and its on-line cost ratio to the CE output NMPC."""
    names = [str(n) for n in baselines["controller"].values]
    learned = next(n for n in names if n.startswith("learned ("))
    j_star = baselines["J_ideal"].values
    cost = {name: baselines["cost"].sel(controller=name).values for name in (learned, output_nmpc)}
    advantages = {
        REPLAY: comparisons[learned].advantages[REPLAY],
        output_nmpc: recovered_advantage(cost[learned], cost[output_nmpc], j_star, baseline=output_nmpc),
    }
    lines = []
    for other, a in advantages.items():
        low, high = a.difference_ci
        verdict = "beats" if low > 0 else "does not beat" if high < 0 else "is not distinguishable from"
        lines.append(
            f"- {learned} **{verdict}** the {other}: mean J of the {other} minus the learned one's "
            f"{a.difference:.3f} [{low:.3f}, {high:.3f}] (> 0: the learned is better); better in "
            f"{a.better_than_baseline} of {j_star.size} scenarios."
        )
    ce, fb = step_times[output_nmpc], step_times[learned]
    lines.append(
        f"- On-line cost, {output_nmpc} / {learned}: mean time per step {ce['mean_s'] / fb['mean_s']:.3g}x, "
        f"p99 {ce['p99_s'] / fb['p99_s']:.3g}x."
    )
    return lines


def controllers_figure(baselines: xr.Dataset, path: Path) -> str:
    comparisons, _, _, step_times = controller_comparisons(baselines)
    return _save(static.controllers_comparison(comparisons, step_times, REPLAY), path)


def gap_time_figure(baselines: xr.Dataset, path: Path) -> str:
    """Mean gap to J* against the on-line time per step (log), every controller."""
    return _save(static.gap_against_time(data.baselines_rows(baselines)), path)
