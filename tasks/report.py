"""The reproduce report: the paper's figures and comparison table from stores and results.

Pure functions from Datasets / records to PNG files and markdown; matplotlib with the
Agg backend, so they run in a worker or on a headless machine.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import xarray as xr  # noqa: E402

from control.model import get_model  # noqa: E402
from storage import schema  # noqa: E402


def _save(figure, path: Path) -> str:
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path.name


def parameter_dispersion(train: xr.Dataset, path: Path) -> str:
    plant = get_model(train.attrs["model"])
    ratios = train["w"].values / np.asarray(plant.w_nominal)
    figure, axis = plt.subplots(figsize=(6, 3.2))
    axis.boxplot(ratios, tick_labels=list(plant.param_names))
    for j in range(ratios.shape[1]):
        axis.scatter(np.full(len(ratios), j + 1) + np.random.default_rng(j).uniform(-0.15, 0.15, len(ratios)),
                     ratios[:, j], s=4, alpha=0.4)
    axis.axhline(1.0, color="gray", lw=0.8)
    axis.set_ylabel("w / w0")
    axis.set_title(f"Parameter dispersion of the training campaign ({len(ratios)} scenarios)")
    return _save(figure, path)


def solve_time_cdf(train: xr.Dataset, path: Path) -> str:
    times = np.sort(train["solve_time"].values[train["status"].values != schema.PENDING])
    figure, axis = plt.subplots(figsize=(6, 3.2))
    axis.step(times, np.arange(1, len(times) + 1) / len(times), where="post")
    axis.set_xlabel("IPOPT wall time per OCP [s]")
    axis.set_ylabel("fraction of solves")
    axis.set_title(f"Cumulative histogram of solve times (median {np.median(times):.2f} s)")
    axis.grid(alpha=0.3)
    return _save(figure, path)


def optimal_input_histogram(train: xr.Dataset, path: Path) -> str:
    solved = np.isin(train["status"].values, schema.SOLVED_CODES)
    u = train["u"].values[solved, :-1].ravel()
    figure, axis = plt.subplots(figsize=(6, 3.2))
    axis.hist(u, bins=60)
    axis.set_yscale("log")
    axis.set_xlabel("optimal input u*")
    axis.set_ylabel("count (log)")
    axis.set_title(f"Optimal inputs of {solved.sum()} trajectories ({u.size} values)")
    return _save(figure, path)


def confusion_matrices(records: dict[int, dict], path: Path, split: str = "by_scenario") -> str:
    """``records``: m -> sweep record with ``confusion``; one row of train/test per m."""
    ms = sorted(records)
    figure, axes = plt.subplots(len(ms), 2, figsize=(6, 2.6 * len(ms)), squeeze=False)
    for row, m in enumerate(ms):
        for col, side in enumerate(("train", "test")):
            matrix = np.asarray(records[m]["confusion"][split][side], dtype=float)
            axis = axes[row, col]
            axis.imshow(matrix, cmap="Blues")
            for (i, j), value in np.ndenumerate(matrix):
                axis.text(j, i, f"{int(value)}", ha="center", va="center", fontsize=8)
            labels = [str(c) for c in range(1, matrix.shape[0] + 1)]
            axis.set_xticks(range(len(labels)), labels)
            axis.set_yticks(range(len(labels)), labels)
            accuracy = np.trace(matrix) / max(matrix.sum(), 1)
            axis.set_title(f"m = {m}, {side} ({split}): {accuracy:.1%}", fontsize=9)
            axis.set_xlabel("predicted class")
            axis.set_ylabel("true class")
    return _save(figure, path)


def closed_loop_comparison(results: xr.Dataset, path: Path) -> str:
    """Mean closed-loop costs per m (left) and the recovered advantage (right).

    Costs rather than per-scenario gains on the left: a gain divides by |J_nom|, which
    explodes when a poor nominal controller ends near J = 0.
    """
    cells = results.isel(M=0, n_q=0, learner=0)
    ms = cells["m"].values
    mean = cells.mean("seed")
    figure, (costs, recovered) = plt.subplots(1, 2, figsize=(9, 3.4))
    costs.plot(ms, mean["J_nominal"].mean("validation_scenario"), "o-", label="nominal controller")
    costs.plot(ms, mean["J_learned"].mean("validation_scenario"), "s-", label="learned controller")
    costs.plot(ms, mean["J_ideal"].mean("validation_scenario"), "k--", label="ideal J* (w known)")
    costs.set_xlabel("m (receding moves per NLP)")
    costs.set_ylabel("mean closed-loop cost J")
    costs.legend(fontsize=8)
    costs.grid(alpha=0.3)
    recovered.plot(ms, 100 * mean["recovered_advantage"], "s-", label="paper reading")
    recovered.fill_between(ms, 100 * mean["recovered_advantage_low"],
                           100 * mean["recovered_advantage_high"], alpha=0.2)
    recovered.plot(ms, 100 * mean["recovered_ratio_of_means"], "^-", label="ratio of means")
    for m, value in PAPER_RECOVERED.items():
        recovered.plot(m, 100 * value, "rx", ms=8)
    recovered.plot([], [], "rx", label="paper")
    recovered.set_xlabel("m (receding moves per NLP)")
    recovered.set_ylabel("recovered advantage [%]")
    recovered.legend(fontsize=8)
    recovered.grid(alpha=0.3)
    figure.suptitle("Closed loop on the validation cloud")
    return _save(figure, path)


def comparison_rows(results: xr.Dataset) -> list[dict]:
    """The paper's section IV table: one row per m (mean over forest seeds)."""
    cells = results.isel(M=0, n_q=0, learner=0)
    rows = []
    for m in cells["m"].values:
        cell = cells.sel(m=m)
        rows.append({
            "m": int(m),
            "samples": int(cell["n_samples"].mean()),
            "gain_ideal": float(cell["gain_ideal"].mean()),
            "gain_learned": float(cell["gain_learned"].mean()),
            "recovered_advantage": float(cell["recovered_advantage"].mean()),
            "ci": (float(cell["recovered_advantage_low"].mean()), float(cell["recovered_advantage_high"].mean())),
            "ratio_of_means": float(cell["recovered_ratio_of_means"].mean()),
            "median_per_scenario": float(cell["recovered_median_per_scenario"].mean()),
            "test_accuracy": float(cell["test_accuracy"].mean()),
            "test_accuracy_by_sample": float(cell["test_accuracy_by_sample"].mean()),
            "beats": int(cell["learned_beats_ideal"].sum()),
        })
    return rows


PAPER_RECOVERED = {10: 0.12, 50: 0.66, 200: 0.78}


def comparison_markdown(rows: list[dict]) -> str:
    lines = [
        "| m | samples | ideal gain | learned gain | recovered (paper reading) [95 % CI] | paper | ratio of means | median per scenario | test acc. by scenario / by sample | beats J* |",
        "|---:|---:|---:|---:|---|---:|---:|---:|---|---:|",
    ]
    for row in rows:
        paper = PAPER_RECOVERED.get(row["m"])
        lines.append(
            f"| {row['m']} | {row['samples']} | {row['gain_ideal']:.1%} | {row['gain_learned']:.1%} | "
            f"{row['recovered_advantage']:.1%} [{row['ci'][0]:.1%}, {row['ci'][1]:.1%}] | "
            f"{'' if paper is None else f'{paper:.0%}'} | {row['ratio_of_means']:.1%} | "
            f"{row['median_per_scenario']:.1%} | {row['test_accuracy']:.1%} / {row['test_accuracy_by_sample']:.1%} | "
            f"{row['beats']} |"
        )
    return "\n".join(lines)
