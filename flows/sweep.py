"""The sweep flow: the (M, m, n_q, learner, seed) trade-off grid, one Dask task per cell.

No NLP is solved: every cell derives its training set from the training store, fits
its learner and simulates the validation cloud in closed loop (tasks.sweeping).
Cells already recorded under ``results`` are not recomputed; the results Dataset
(``<results>/sweep.zarr``) is rebuilt from all records at the end, and a table
artifact shows the grid in Prefect.
"""

from __future__ import annotations

import itertools
import time
from pathlib import Path
from typing import Annotated, Any, Literal

from prefect import flow, get_run_logger
from prefect.artifacts import create_table_artifact
from pydantic import ConfigDict, Field

from flows.config import ClusterOptions
from flows.generate import counted_as_finished, task_runner_for, workers_report_here
from flows.runs import label_this_run
from learning.learners import LEARNERS
from plants.model import get_model
from storage import schema
from storage.results import cell_key, load_cell, save_cell, write_results
from storage.store import TrajectoryStore
from storage.training import check_window_lengths
from tasks.prefect_tasks import evaluate_cell_task
from tasks.sweeping import sweep_context

LearnerName = Literal[tuple(sorted(LEARNERS))]  # type: ignore[valid-type]


class SweepConfig(ClusterOptions):
    """Which stores to learn from and evaluate on, and the grid to sweep."""

    model_config = ConfigDict(extra="forbid")

    train_store: str = Field(..., min_length=1, description="Training campaign store (sampled w).")
    ideal_store: str = Field(..., min_length=1, description="Validation campaign solved with the true w (J*).")
    nominal_store: str = Field(
        ..., min_length=1, description="The validation x0s solved with w = w0: the nominal controller's data."
    )
    results: str = Field("runs/sweep", min_length=1, description="Directory of the cell records and sweep.zarr.")
    M: list[Annotated[int, Field(ge=0)]] | None = Field(
        None, min_length=1, description="Observation windows M; empty: the plant's (the reactor: 10)."
    )
    m: list[Annotated[int, Field(ge=1)]] | None = Field(
        None, min_length=1, description="Receding moves per NLP, m; empty: the plant's (the reactor: 10 ... 200)."
    )
    n_q: list[Annotated[int, Field(ge=1)]] | None = Field(
        None, description="Training scenarios used (the first n_q solved); empty: all solved."
    )
    learners: list[LearnerName] | None = Field(
        None, min_length=1, description="Learners to fit; empty: the plant's (a classifier where it declares classes)."
    )
    seeds: list[Annotated[int, Field(ge=0)]] = Field([0], min_length=1, description="Learner / split seeds.")
    warmup: Literal["pad", "upper", "lower"] = Field(
        "pad", description="Input before M + 1 measurements exist: pad with y_0, or hold a bound."
    )
    scores: Literal["held_out", "splits"] = Field(
        "held_out",
        description="Accuracies of the learned controller itself (by scenario on the ideal campaign, "
        "by sample out of bag), or the paper's 33 % splits (two more forest fits per cell).",
    )
    export_controllers: str | None = Field(
        None,
        description="Directory to export the learned controllers of the first seed's cells to "
        "(skops + JSON); empty: no export.",
    )


def _cells(config: SweepConfig, n_solved: int) -> list[dict]:
    n_q_values = config.n_q or [n_solved]
    return [
        {"M": M, "m": m, "n_q": n_q, "learner": learner, "seed": seed}
        for M, m, n_q, learner, seed in itertools.product(
            sorted(set(config.M)),
            sorted(set(config.m)),
            sorted(set(n_q_values)),
            sorted(set(config.learners)),
            sorted(set(config.seeds)),
        )
    ]


def controller_directory(config: SweepConfig, cell: dict) -> Path | None:
    """Where a cell's controller is exported: ``m{m}`` when M, n_q and the learner are
    fixed, else a name with all of them; None for cells that export nothing."""
    if not config.export_controllers or cell["seed"] != min(config.seeds):
        return None
    # Empty M or learners: the plant's one value.
    single = all(len(set(values or [0])) == 1 for values in (config.M, config.learners, config.n_q))
    name = f"m{cell['m']}" if single else f"M{cell['M']}-m{cell['m']}-nq{cell['n_q']}-{cell['learner']}"
    return Path(config.export_controllers) / name


def _largest_first(todo: list[tuple[str, dict]]) -> list[tuple[str, dict]]:
    """Cells with the most training samples (m, n_q) first: the long cells start while
    every worker is free, the short ones fill in at the end; records are the same."""
    return sorted(todo, key=lambda item: -item[1]["m"] * item[1]["n_q"])


def _table_rows(records: list[dict]) -> list[dict[str, Any]]:
    rows = []
    for record in records:
        metrics = record["metrics"]
        rows.append(
            {
                **record["cell"],
                "gain_ideal": round(metrics["gain_ideal"], 4),
                "gain_learned": round(metrics["gain_learned"], 4),
                "recovered_advantage": round(metrics["recovered_advantage"], 4),
                "ci_low": round(metrics["recovered_advantage_low"], 4),
                "ci_high": round(metrics["recovered_advantage_high"], 4),
                "ratio_of_means": round(metrics["recovered_ratio_of_means"], 4),
                "test_accuracy": round(metrics["test_accuracy"], 4),
            }
        )
    return rows


def _checked_against_stores(config: SweepConfig, train: TrajectoryStore) -> tuple[SweepConfig, int]:
    """``config`` with the plant's learners, M and m where they are empty, checked against
    the campaigns' horizons and the training store's solved scenarios (also returned)."""
    plant = get_model(train.spec.model)
    defaults = {"learners": [plant.learner], "M": [plant.study_sizes.M], "m": list(plant.study_sizes.m_values)}
    config = config.model_copy(update={k: v for k, v in defaults.items() if getattr(config, k) is None})
    horizon = TrajectoryStore(config.ideal_store).spec.grid.horizon
    train_horizon = train.spec.grid.horizon
    for M, m in itertools.product(config.M, config.m):
        check_window_lengths(M, m, min(horizon, train_horizon))
    n_solved = schema.solved_count(train.counts())
    for n_q in config.n_q or []:
        if n_q > n_solved:
            raise ValueError(f"n_q: must be <= {n_solved} (solved scenarios of {train.url}), got {n_q}")
    return config, n_solved


def _compute_cells(config: SweepConfig, train_url: str, context: dict, todo: list[tuple[str, dict]], exports) -> int:
    """One task per cell of ``todo``, each record saved as it lands; the NLP solves the
    cells made (which must be 0)."""
    solves = 0
    with task_runner_for(config) as runner, workers_report_here():
        futures = {
            runner.submit(
                evaluate_cell_task,
                parameters={
                    "train_url": train_url,
                    "ideal_url": config.ideal_store,
                    "nominal_url": config.nominal_store,
                    "cell": cell,
                    "warmup": config.warmup,
                    "context": context,
                    "export_to": None if exports[key] is None else str(exports[key]),
                },
            ): key
            for key, cell in todo
        }
        for future in counted_as_finished(futures, "sweep cells", unit="cells"):
            record = future.result()
            save_cell(config.results, futures[future], record)
            solves += record["metrics"]["solves_during_cell"]
    return solves


@flow(
    name="sweep",
    description="Sweep the (M, m, n_q, learner, seed) grid from stored solves; solves no NLP.",
    validate_parameters=True,
)
def sweep(config: SweepConfig) -> dict[str, Any]:
    label_this_run()
    started = time.perf_counter()
    train = TrajectoryStore(config.train_store)
    config, n_solved = _checked_against_stores(config, train)
    context = sweep_context(config.train_store, config.ideal_store, config.nominal_store, config.warmup, config.scores)
    cells = _cells(config, n_solved)
    keys = [cell_key(context, cell) for cell in cells]
    exports = {key: controller_directory(config, cell) for key, cell in zip(keys, cells, strict=True)}
    # A recorded cell whose export is missing (a new export directory) is computed again.
    todo = _largest_first(
        [
            (key, cell)
            for key, cell in zip(keys, cells, strict=True)
            if load_cell(config.results, key) is None
            or (exports[key] is not None and not (exports[key] / "controller.json").exists())
        ]
    )
    get_run_logger().info("%d cells, %d already recorded, %d to compute", len(cells), len(cells) - len(todo), len(todo))
    solves = _compute_cells(config, train.url, context, todo, exports) if todo else 0
    records = [load_cell(config.results, key) for key in keys]
    url = write_results(config.results, records)
    create_table_artifact(
        table=_table_rows(records), key="sweep-results", description=f"Sweep results, written to {url}"
    )
    return {
        "results": url,
        "cells": len(cells),
        "computed": len(todo),
        "reused": len(cells) - len(todo),
        "solves": solves,
        "wall_time": time.perf_counter() - started,
        "records": records,
    }
