"""Sweep results: one record per grid cell, assembled into one xarray Dataset.

A cell is (M, m, n_q, learner, seed) on given training / validation stores.  Each
finished cell is written as its own small JSON record under ``<results>/cells/``
(atomic rename), so a sweep that is interrupted or extended recomputes nothing it
already has.  ``<results>/sweep.zarr`` is the Dataset of all records, rewritten from
them after every sweep: dims (M, m, n_q, learner, seed), plus ``validation_scenario``
for the per-scenario costs.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import xarray as xr

from storage import schema
from storage.store import consolidating_quietly

GRID_DIMS = ("M", "m", "n_q", "learner", "seed")
SCALAR_VARIABLES = (
    "recovered_advantage",
    "recovered_advantage_low",
    "recovered_advantage_high",
    "recovered_ratio_of_means",
    "recovered_ratio_of_means_low",
    "recovered_ratio_of_means_high",
    "recovered_median_per_scenario",
    "gain_ideal",
    "gain_learned",
    "test_accuracy",
    "train_accuracy",
    "test_accuracy_by_sample",
    "train_accuracy_by_sample",
    "learned_beats_ideal",
    "nominal_beats_ideal",
    "n_samples",
    "solves_during_cell",
)
PER_SCENARIO_VARIABLES = ("J_ideal", "J_nominal", "J_learned")


def cell_key(context: dict, cell: dict) -> str:
    """Stable name of a cell on given stores (``context``: store URLs, configs, warm-up)."""
    text = json.dumps({"context": context, "cell": cell}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def cells_directory(results_dir) -> Path:
    path = Path(results_dir) / "cells"
    path.mkdir(parents=True, exist_ok=True)
    return path


def save_record(directory: Path, key: str, record: dict) -> None:
    """``<directory>/<key>.json``, written whole or not at all (atomic rename)."""
    partial = directory / f".{key}.partial"
    partial.write_text(json.dumps(record, sort_keys=True))
    os.replace(partial, directory / f"{key}.json")


def load_record(directory: Path, key: str) -> dict | None:
    path = directory / f"{key}.json"
    return json.loads(path.read_text()) if path.exists() else None


def save_cell(results_dir, key: str, record: dict) -> None:
    save_record(cells_directory(results_dir), key, record)


def load_cell(results_dir, key: str) -> dict | None:
    return load_record(cells_directory(results_dir), key)


def assemble(records: list[dict]) -> xr.Dataset:
    """The Dataset of ``records`` (each with the GRID_DIMS, scalars and per-scenario costs):
    a table of cells unstacked onto the grid, NaN where a cell has no record."""
    if not records:
        raise ValueError("records: nothing to assemble")
    scenarios = np.asarray(records[0]["scenario"], dtype=np.int64)
    if any(not np.array_equal(record["scenario"], scenarios) for record in records):
        raise ValueError("records: cells were evaluated on different validation scenarios")
    if len({tuple(record["cell"][dim] for dim in GRID_DIMS) for record in records}) != len(records):
        raise ValueError("records: a cell is recorded more than once")
    cells = xr.Dataset(
        {
            name: ("cell", np.asarray([record["metrics"].get(name, np.nan) for record in records], dtype=float))
            for name in SCALAR_VARIABLES
        }
        | {
            name: (("cell", "validation_scenario"), np.asarray([record[name] for record in records], dtype=float))
            for name in PER_SCENARIO_VARIABLES
        },
        coords={
            dim: (
                "cell",
                np.asarray([record["cell"][dim] for record in records], dtype=object if dim == "learner" else None),
            )
            for dim in GRID_DIMS
        }
        | {"validation_scenario": scenarios},
    )
    ds = cells.set_index(cell=list(GRID_DIMS)).unstack("cell").transpose(*GRID_DIMS, ...)
    ds.attrs["context"] = json.dumps(records[0]["context"], sort_keys=True)
    ds["recovered_advantage"].attrs["long_name"] = "mean(gain_learned) / mean(gain_ideal), the paper's reading"
    ds["recovered_ratio_of_means"].attrs["long_name"] = "(mean J_nom - mean J_ML) / (mean J_nom - mean J*)"
    estimates = records[0].get("score_estimates", {})
    by_scenario = estimates.get("by_scenario", "33 % split")
    by_sample = estimates.get("by_sample", "33 % split")
    ds["test_accuracy"].attrs["long_name"] = f"test accuracy by scenario (no leakage): {by_scenario}"
    ds["test_accuracy_by_sample"].attrs["long_name"] = f"test accuracy by sample (leaks, as the paper's): {by_sample}"
    return ds


def results_url(results_dir) -> str:
    """Where the sweep's results Dataset of ``results_dir`` lives."""
    return str(Path(results_dir) / schema.RESULTS_STORE)


def open_results(results_dir) -> xr.Dataset:
    """The sweep's results Dataset ``<results_dir>/sweep.zarr``, opened lazily."""
    return xr.open_dataset(results_url(results_dir), engine="zarr", zarr_format=3, chunks=None, cache=False)


def write_results(results_dir, records: list[dict]) -> str:
    url = results_url(results_dir)
    with consolidating_quietly():
        assemble(records).to_zarr(url, mode="w", zarr_format=3)
    return url
