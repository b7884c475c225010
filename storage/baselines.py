"""Results of the baselines stage (every controller on the validation cloud).

One small zarr store per chunk of validation scenarios, ``<directory>/chunks/<key>.zarr``
(:func:`chunk_dataset`: the Dataset below on the chunk's scenarios, built from its closed
loops), written under a temporary name and renamed into place, so a chunk is recorded whole
or not at all and a rerun recomputes nothing it has.  ``<directory>/baselines.zarr`` is
their concatenation by scenario id (:func:`assemble`), one xarray Dataset:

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

Why a store per chunk rather than regions of one ``baselines.zarr`` made up front, as the
trajectory store is written: a chunk's key is what its results depend on and its scenarios
(:func:`chunk_key`), so a rerun with more scenarios, another chunk size or another order
reuses every chunk it has, and a rename is the whole commit.  One store written by region
would fix every scenario's place before the first chunk ran, need a commit index of its
own, and be remade whenever the scenarios or the chunking changed.

A chunk recorded before the chunks were Datasets (a JSON record, ``<key>.json``, with or
without the closed loops) counts as not recorded (:func:`chunk_recorded`): a rerun computes
it again (the same costs) rather than reading an older layout.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import xarray as xr

from storage import schema
from storage.results import load_record, save_record
from storage.store import consolidating_quietly, load_here, renamed_into_place

if TYPE_CHECKING:
    from closed_loop.baselines import BaselineRun

#: Closed-loop trajectories: variable -> the coordinate of its last axis.
TRAJECTORIES = {"x": "state", "u": "input", "y": "output"}
STEP_SECONDS_LONG_NAME = (
    "wall seconds of the control step; a batched controller's call divided by its chunk's scenarios"
)


def chunk_key(context: dict, scenarios) -> str:
    """Stable name of one chunk's record: what its result depends on, and its scenarios."""
    text = json.dumps({"context": context, "scenarios": [int(s) for s in scenarios]}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def chunks_directory(directory) -> Path:
    path = Path(directory) / "chunks"
    path.mkdir(parents=True, exist_ok=True)
    return path


def save_chunk(directory, key: str, record: dict) -> None:
    """A JSON record under ``<directory>/chunks/`` (the certify stage's chunks)."""
    save_record(chunks_directory(directory), key, record)


def load_chunk(directory, key: str) -> dict | None:
    return load_record(chunks_directory(directory), key)


def chunk_path(directory, key: str) -> Path:
    return chunks_directory(directory) / f"{key}.zarr"


def chunk_recorded(directory, key: str) -> bool:
    """Whether the chunk's Dataset is there (a JSON record of an older layout does not count)."""
    return (chunk_path(directory, key) / "zarr.json").exists()


def save_chunk_dataset(directory, key: str, chunk: xr.Dataset) -> None:
    """``chunk`` (:func:`chunk_dataset`) as ``<directory>/chunks/<key>.zarr``, whole or not at all."""
    try:
        with consolidating_quietly():
            renamed_into_place(str(chunk_path(directory, key)), lambda where: chunk.to_zarr(where, zarr_format=3))
    except FileExistsError:
        pass  # another writer recorded this chunk first: the same results, a function of the key


def open_chunk(directory, key: str) -> xr.Dataset:
    """The chunk's Dataset, read into memory, without its on-disk encoding (its zarr chunks
    are this chunk's size, not the assembled Dataset's)."""
    return load_here(xr.open_zarr(str(chunk_path(directory, key)), zarr_format=3)).drop_encoding()


def chunk_dataset(
    run: BaselineRun, ideal: xr.Dataset, context: dict, under_dropout: tuple[float, BaselineRun] | None = None
) -> xr.Dataset:
    """The Dataset of one chunk's closed loops (``run``, on the scenarios of ``ideal``, the
    ideal store's selection), and with ``under_dropout`` (rate, the run of the controllers
    that read outputs, readings lost at that rate) its two dropout variables."""
    names = np.asarray(list(run.results), dtype=object)
    per_controller = [_controller_loops(run, name) for name in names]
    ds = xr.concat(per_controller, dim="controller", data_vars="all", coords="minimal", compat="equals", join="exact")
    names_of = {dim: np.asarray([str(v) for v in ideal[dim].values], dtype=object) for dim in TRAJECTORIES.values()}
    ds = ds.transpose("controller", "validation_scenario", ...).assign_coords(
        {
            "controller": names,
            "validation_scenario": ideal["scenario"].values.astype(np.int64),
            "step": np.arange(ds.sizes["step"]),
            "time": ideal["time"].values.astype(float),
        }
        | names_of
    )
    knows = run.knows()
    ds["J_ideal"] = ("validation_scenario", ideal["cost"].values.astype(float))
    ds["knows"] = ("controller", np.asarray([knows[name] for name in names], dtype=object))
    if under_dropout is not None:
        rate, dropout_run = under_dropout
        ds = ds.assign(_dropout_variables(dropout_run, ds)).assign_attrs(dropout_rate=float(rate))
    ds["step_seconds"].attrs["long_name"] = STEP_SECONDS_LONG_NAME
    return ds.assign_attrs(context=json.dumps(context, sort_keys=True))


def _controller_loops(run: BaselineRun, name: str) -> xr.Dataset:
    """One controller's closed loops on the chunk: (validation_scenario, ...) variables."""
    result = run.results[name]
    none_failed = np.zeros(result.cost.shape, dtype=np.int64)
    loops = ("validation_scenario", "time")
    return xr.Dataset(
        {
            "cost": ("validation_scenario", np.asarray(result.cost, dtype=float)),
            "left_validity": ("validation_scenario", np.asarray(result.left_validity, dtype=bool)),
            "failed_solves": ("validation_scenario", np.asarray(run.failed_solves.get(name, none_failed), np.int64)),
            "failed_estimates": (
                "validation_scenario",
                np.asarray(run.failed_estimates.get(name, none_failed), np.int64),
            ),
            # The closed loop times its steps as (step, scenario).
            "step_seconds": (("step", "validation_scenario"), np.asarray(result.step_seconds, dtype=float)),
            "x": ((*loops, "state"), np.asarray(result.x, dtype=float)),
            # One input per step: NaN at the last time, as a campaign store holds it.
            "u": xr.DataArray(np.asarray(result.u, dtype=float), dims=(*loops, "input")).pad(time=(0, 1)),
            "y": ((*loops, "output"), np.asarray(result.y, dtype=float)),
        }
    )


def _dropout_variables(run: BaselineRun, chunk: xr.Dataset) -> xr.Dataset:
    """``cost_under_dropout`` and ``held_steps`` of the controllers ``run`` ran, on the
    controllers of ``chunk``: NaN cost and 0 held steps for those it did not run."""
    ran = list(run.results)
    none_held = np.zeros(chunk.sizes["validation_scenario"], dtype=np.int64)
    held = [run.results[name].held_steps for name in ran]
    shape = (len(ran), chunk.sizes["validation_scenario"])
    dims = ("controller", "validation_scenario")
    variables = xr.Dataset(
        {
            "cost_under_dropout": (dims, np.asarray([run.results[name].cost for name in ran], float).reshape(shape)),
            "held_steps": (dims, np.asarray([none_held if h is None else h for h in held], np.int64).reshape(shape)),
        },
        coords={"controller": np.asarray(ran, dtype=object), "validation_scenario": chunk["validation_scenario"]},
    )
    return variables.reindex(controller=chunk["controller"], fill_value={"cost_under_dropout": np.nan, "held_steps": 0})


def assemble(chunks: list[xr.Dataset]) -> xr.Dataset:
    """The Dataset of the ``chunks`` (:func:`chunk_dataset`), by scenario id (whatever the chunking was)."""
    if not chunks:
        raise ValueError("chunks: nothing to assemble")
    names = list(chunks[0]["controller"].values)
    if any(list(chunk["controller"].values) != names for chunk in chunks):
        raise ValueError("chunks: they ran different controllers")
    scenario = np.concatenate([chunk["validation_scenario"].values for chunk in chunks])
    if np.unique(scenario).size != scenario.size:
        raise ValueError("chunks: a validation scenario is in more than one chunk")
    if len({chunk.attrs.get("dropout_rate") for chunk in chunks}) != 1:
        raise ValueError("chunks: they ran under different dropout rates")
    try:
        ds = xr.concat(
            chunks,
            dim="validation_scenario",
            data_vars="minimal",
            coords="minimal",
            compat="equals",
            join="exact",
            combine_attrs="override",
        )
    except ValueError as error:
        raise ValueError(f"chunks: of different plants, horizons or controllers ({error})") from None
    return ds.sortby("validation_scenario")


def baselines_url(directory) -> str:
    """Where the baselines stage of ``directory`` keeps its Dataset."""
    return str(Path(directory) / schema.BASELINES_STORE)


def write_baselines(directory, chunks: list[xr.Dataset]) -> str:
    url = baselines_url(directory)
    with consolidating_quietly():
        assemble(chunks).to_zarr(url, mode="w", zarr_format=3)
    return url


def open_baselines(url) -> xr.Dataset:
    """The baselines Dataset at ``url`` (:func:`baselines_url`), read into memory (it is small)."""
    return load_here(xr.open_zarr(str(url), zarr_format=3))
