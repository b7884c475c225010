"""The aggregate flow's report: the gap to J* and the advantage over the nominal replay
against the round, pooled over the learner seeds (each scenario's cost averaged over
the seeds, intervals by bootstrap over scenarios)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import xarray as xr

from closed_loop.metrics import gap_to_ideal, recovered_advantage
from figures import static


def _percent(value: float, ci=None) -> str:
    text = f"{100 * value:.1f} %"
    return text if ci is None else f"{text} [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


def round_markdown(record: dict) -> str:
    return "\n".join(
        [
            f"# Aggregation, seed {record['seed']}, round {record['round']}",
            "",
            f"Training samples: {record['samples']}; relabel solves this round: {record['relabel_solves']}.",
            "",
            "| mean J | gap to J* [95 % CI] | advantage over the nominal replay [95 % CI] | "
            "mean J_replay - mean J [95 % CI] | gap / round 0's |",
            "|---:|---:|---:|---:|---:|",
            f"| {record['mean_cost']:.4f} | {_percent(record['gap'], record['gap_ci'])} | "
            f"{_percent(record['advantage_over_replay'], record['advantage_ci'])} | "
            f"{record['difference_to_replay']:.3f} "
            f"[{record['difference_ci'][0]:.3f}, {record['difference_ci'][1]:.3f}] | "
            f"{record['gap_vs_round0']:.2f} |",
        ]
    )


def pooled_rounds(results: xr.Dataset) -> list[dict]:
    """One row per round: the learned feedback's cost per scenario averaged over the seeds,
    against J* and the replay on the scenarios where both are known."""
    j_star, j_replay = results["ideal_cost"].values, results["replay_cost"].values
    usable = np.isfinite(j_replay)
    rows = []
    round0_gap = None
    for r in results["round"].values:
        j = results["cost"].sel(round=r).mean("seed").values[usable]
        gap = gap_to_ideal(j, j_star[usable])
        over = recovered_advantage(j, j_replay[usable], j_star[usable], baseline="nominal replay")
        round0_gap = gap.mean if round0_gap is None else round0_gap
        rows.append(
            {
                "round": int(r),
                "mean_cost": float(j.mean()),
                "gap": gap.mean,
                "gap_ci": list(gap.ci),
                "advantage_over_replay": over.ratio_of_means,
                "advantage_ci": list(over.ci),
                "difference_to_replay": over.difference,
                "difference_ci": list(over.difference_ci),
                "better_than_replay": over.better_than_baseline,
                "n_scenarios": int(usable.sum()),
                "gap_vs_round0": float(gap.mean / round0_gap),
                "samples": float(results["samples"].sel(round=r).mean()),
                "relabel_solves": int(results["relabel_solves"].sel(round=r).sum()),
                "relabel_solve_seconds": float(results["relabel_solve_seconds"].sel(round=r).sum()),
                "relabel_failed": int(results["relabel_failed"].sel(round=r).sum()),
                "fit_seconds": float(results["fit_seconds"].sel(round=r).sum()),
            }
        )
    replay = gap_to_ideal(j_replay[usable], j_star[usable])
    for row in rows:
        row["replay_gap"], row["replay_gap_ci"] = replay.mean, list(replay.ci)
    return rows


def gap_figure(rows: list[dict], path: Path) -> str:
    return static.save_png(static.aggregation_gap(rows), path)


def report_markdown(results: xr.Dataset, rows: list[dict], figure: str) -> str:
    config = json.loads(results.attrs["config"])
    seeds = [int(seed) for seed in results["seed"].values]
    lines = [
        "# On-policy data aggregation",
        "",
        f"Learner `{config['learner']}`, M = {config['M']}, m = {config['m']}, seeds {seeds}; each round relabels "
        f"{config['cloud_size']} new scenarios at switch times {json.loads(results.attrs['switch_times'])} and "
        "refits on the campaign plus every relabel so far.  Scored on the validation cloud "
        f"({rows[0]['n_scenarios']} scenarios, never trained on); costs averaged over the seeds per scenario, "
        "95 % intervals by bootstrap over scenarios.",
        "",
        "| round | training samples (mean per seed) | relabel solves (all seeds) | their solve time | mean J | "
        "gap to J* [95 % CI] | gap / round 0 | advantage over the nominal replay [95 % CI] | "
        "mean J_replay - mean J [95 % CI] | scenarios better than the replay |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        lines.append(
            f"| {row['round']} | {row['samples']:.0f} | {row['relabel_solves']} | "
            f"{row['relabel_solve_seconds']:.0f} s | "
            f"{row['mean_cost']:.4f} | {_percent(row['gap'], row['gap_ci'])} | {row['gap_vs_round0']:.2f} | "
            f"{_percent(row['advantage_over_replay'], row['advantage_ci'])} | "
            f"{row['difference_to_replay']:.3f} [{row['difference_ci'][0]:.3f}, {row['difference_ci'][1]:.3f}] | "
            f"{row['better_than_replay']} / {row['n_scenarios']} |"
        )
    last = rows[-1]
    beats = last["difference_ci"][0] > 0
    halves = last["gap_vs_round0"] <= 0.5
    lines += [
        "",
        f"Nominal open-loop replay (knows x0 and w0): gap to J* {_percent(last['replay_gap'], last['replay_gap_ci'])}.",
        "",
        f"After round {last['round']}: the learned output feedback "
        + (
            "**beats** the nominal replay (the 95 % interval of mean J_replay - mean J excludes 0)"
            if beats
            else "does **not** beat the nominal replay (the interval of mean J_replay - mean J "
            "does not exclude 0, or is below it)"
        )
        + f", and its mean gap to J* is {last['gap_vs_round0']:.2f} times round 0's "
        + ("(halved or better)." if halves else "(not halved)."),
        "",
        f"![gap to J* against the round]({figure})",
    ]
    return "\n".join(lines) + "\n"
