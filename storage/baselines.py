"""Results of the baselines stage (every controller on the validation cloud).

One JSON record per chunk of validation scenarios under ``<directory>/chunks/``
(atomic rename, as the sweep's cells: a rerun recomputes nothing it has), assembled
into ``<directory>/baselines.zarr``, one xarray Dataset:

| variable | dims | meaning |
|---|---|---|
| ``cost`` | (controller, validation_scenario) | closed-loop cost J |
| ``J_ideal`` | (validation_scenario) | J* of the ideal store |
| ``step_seconds`` | (controller, validation_scenario, step) | wall seconds of the control step |
| ``left_validity`` | (controller, validation_scenario) | the state left the model's validity box |
| ``failed_solves`` | (controller, validation_scenario) | NMPC solves that failed (0 for the others) |
| ``failed_estimates`` | (controller, validation_scenario) | estimates that failed (0 for the others) |
| ``knows`` | (controller) | what the controller knows beyond its outputs |
| ``x``, ``u``, ``y`` | (controller, validation_scenario, time, state / input / output) | the closed loop |
| ``cost_under_dropout`` | (controller, validation_scenario) | J, readings lost at ``dropout_rate`` and held |
| ``held_steps`` | (controller, validation_scenario) | steps whose reading was lost and the input held |

``u`` is the applied input, held on [t_k, t_k+1), NaN at the last time (as in a campaign store).
The two dropout variables and the ``dropout_rate`` attribute exist where the stage ran with
one; a controller that reads no output (a replay, the state NMPC) is not run again: NaN cost,
0 held steps.

The trajectories are what the closed loops computed anyway; a chunk recorded before they
were kept (no ``x`` in its record) counts as not recorded (:func:`has_trajectories`), so a
rerun computes it again rather than assembling a Dataset without them.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import xarray as xr

from storage import schema
from storage.results import load_record, save_record
from storage.store import consolidating_quietly, load_here

PER_SCENARIO = ("cost", "left_validity", "failed_solves", "failed_estimates")
#: Closed-loop trajectories of a record: variable -> the coordinate of its last axis.
TRAJECTORIES = {"x": "state", "u": "input", "y": "output"}


def has_trajectories(record: dict | None) -> bool:
    return record is not None and all(name in record for name in (*TRAJECTORIES, "time", "names"))


def chunk_key(context: dict, scenarios) -> str:
    """Stable name of one chunk's record: what its result depends on, and its scenarios."""
    text = json.dumps({"context": context, "scenarios": [int(s) for s in scenarios]}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def chunks_directory(directory) -> Path:
    path = Path(directory) / "chunks"
    path.mkdir(parents=True, exist_ok=True)
    return path


def save_chunk(directory, key: str, record: dict) -> None:
    save_record(chunks_directory(directory), key, record)


def load_chunk(directory, key: str) -> dict | None:
    return load_record(chunks_directory(directory), key)


def assemble(records: list[dict]) -> xr.Dataset:
    """The Dataset of chunk ``records``, by scenario id (whatever the chunking was)."""
    if not records:
        raise ValueError("records: nothing to assemble")
    names = list(records[0]["controllers"])
    if any(list(r["controllers"]) != names for r in records):
        raise ValueError("records: chunks ran different controllers")
    scenario = np.concatenate([np.asarray(r["scenario"], dtype=np.int64) for r in records])
    if np.unique(scenario).size != scenario.size:
        raise ValueError("records: a validation scenario is in more than one chunk")
    order = np.argsort(scenario)

    def stacked(variable: str, dtype) -> np.ndarray:
        per_chunk = [np.stack([np.asarray(r[variable][name], dtype=dtype) for name in names]) for r in records]
        return np.concatenate(per_chunk, axis=1)[:, order]

    data: dict[str, tuple[tuple[str, ...], np.ndarray]] = {
        variable: (
            ("controller", "validation_scenario"),
            stacked(
                variable,
                bool if variable == "left_validity" else (np.int64 if variable.startswith("failed") else float),
            ),
        )
        for variable in PER_SCENARIO
    }
    # Records hold step seconds as (step, scenario) lists, the closed loop's layout.
    seconds = np.concatenate(
        [np.stack([np.asarray(r["step_seconds"][name], dtype=float).T for name in names]) for r in records], axis=1
    )[:, order]
    data["step_seconds"] = (("controller", "validation_scenario", "step"), seconds)
    data["J_ideal"] = (
        ("validation_scenario",),
        np.concatenate([np.asarray(r["J_ideal"], dtype=float) for r in records])[order],
    )
    data["knows"] = (("controller",), np.asarray([records[0]["knows"][n] for n in names], dtype=object))
    coords = {
        "controller": np.asarray(names, dtype=object),
        "validation_scenario": scenario[order],
        "step": np.arange(seconds.shape[2]),
    }
    if all(has_trajectories(r) for r in records):
        if any(r["names"] != records[0]["names"] or r["time"] != records[0]["time"] for r in records):
            raise ValueError("records: chunks of different plants or horizons")
        time = np.asarray(records[0]["time"], dtype=float)
        for variable, dim in TRAJECTORIES.items():
            values = np.concatenate(
                [np.stack([np.asarray(r[variable][name], dtype=float) for name in names]) for r in records], axis=1
            )[:, order]
            if variable == "u":  # one input per step: NaN at the last time, as a campaign store holds it
                values = np.concatenate([values, np.full(values[:, :, :1].shape, np.nan)], axis=2)
            data[variable] = (("controller", "validation_scenario", "time", dim), values)
            coords[dim] = np.asarray(records[0]["names"][dim], dtype=object)
        coords["time"] = time
    dropout = _under_dropout(records, names, order)
    data |= dropout.pop("data")
    ds = xr.Dataset(data, coords=coords)
    ds.attrs |= dropout
    ds.attrs["context"] = json.dumps(records[0]["context"], sort_keys=True)
    ds["step_seconds"].attrs["long_name"] = (
        "wall seconds of the control step; a batched controller's call divided by its chunk's scenarios"
    )
    return ds


def _under_dropout(records: list[dict], names: list[str], order: np.ndarray) -> dict:
    """The records' runs under dropouts (``run_chunk``'s ``under_dropout``): the two
    variables and the ``dropout_rate`` attribute, or nothing where none ran."""
    if not any("under_dropout" in r for r in records):
        return {"data": {}}
    runs: list[dict] = [r.get("under_dropout") or {} for r in records]
    if len({run.get("rate") for run in runs}) != 1:
        raise ValueError("records: chunks ran under different dropout rates")

    def stacked(variable: str, missing: float) -> np.ndarray:
        rows = []
        for run, record in zip(runs, records, strict=True):
            absent = [missing] * len(record["scenario"])
            rows.append(np.stack([np.asarray(run[variable].get(name, absent), dtype=np.float64) for name in names]))
        return np.concatenate(rows, axis=1)[:, order]

    dims = ("controller", "validation_scenario")
    data = {
        "cost_under_dropout": (dims, stacked("cost", np.nan)),
        "held_steps": (dims, stacked("held_steps", 0).astype(np.int64)),
    }
    return {"data": data, "dropout_rate": float(runs[0]["rate"])}


def baselines_url(directory) -> str:
    """Where the baselines stage of ``directory`` keeps its Dataset."""
    return str(Path(directory) / schema.BASELINES_STORE)


def write_baselines(directory, records: list[dict]) -> str:
    url = baselines_url(directory)
    with consolidating_quietly():
        assemble(records).to_zarr(url, mode="w", zarr_format=3)
    return url


def open_baselines(url) -> xr.Dataset:
    """The baselines Dataset at ``url`` (:func:`baselines_url`), read into memory (it is small)."""
    return load_here(xr.open_zarr(str(url), zarr_format=3))
