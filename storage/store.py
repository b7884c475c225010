"""The trajectory store: one campaign = one zarr v3 store = one xarray Dataset.

Template first, then regions: :meth:`TrajectoryStore.create` writes the metadata and
the coordinates only (every per-scenario array reads as its fill value: ``status``
pending, x0 and w NaN), whatever the number of scenarios.  A chunk of the API is a work
unit and one zarr shard of every per-scenario variable: its solve task writes
``region={"scenario": slice(a, b)}`` of exactly that shard (results with their plan x0,
w, a pure function of (seed, id)), ``status`` next and its entry of the work-unit index last,
so a unit counts as done only once all of its data is in, and no two writers ever
write one object.  Planning lists the index's objects, one per finished unit.  Stores
of layout 1 (schema 3 and before: plan written at creation, one file per chunk) open,
read and resume as they were written (see ``storage/schema.py``).

Creation is all or nothing, so a creation cut off (a full disk, a killed process, two
creators at once) leaves either nothing or a store the same command finishes: on local
disk the template is written under a temporary name beside the store and renamed into
place (one rename wins); on an object store a ``.creating`` marker goes first, the
root ``zarr.json`` last (a conditional put), and a prefix holding the marker but no root
metadata counts as not created yet.  Any fsspec URL works (``s3://bucket/key`` with
``storage_options``); a plain path is a local directory.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import json
import math
import os
import queue
import shutil
import tempfile
import threading
import uuid
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import fsspec
import numpy as np
import zarr
from fsspec.implementations.local import LocalFileSystem
from zarr.core.sync import sync

from optimal_control.campaign import CampaignSpec
from optimal_control.relabel import applied_digest, relabel_rows
from plants.model import PlantModel
from plants.sampling import ScenarioDraws, draw_scenarios
from storage import schema

if TYPE_CHECKING:
    import xarray as xr


@contextlib.contextmanager
def consolidating_quietly() -> Iterator[None]:
    """Around a write that consolidates metadata: zarr warns that consolidated metadata is
    not in the v3 spec yet; xarray users still get faster opens from it, and the store
    stays readable without it.  Only these writes are silenced, not the process."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Consolidated metadata", category=UserWarning)
        yield


class StoreConfigMismatch(ValueError):
    """The store exists and was made for another campaign."""


class StoreError(ValueError):
    """The URL names something that is not a usable campaign store: a plain file, a
    directory of other things, or a store whose metadata is damaged."""


ROOT_METADATA = "zarr.json"
#: On an object store, the object that says "creation under way": written before the
#: template, removed after its root metadata.
CREATING_MARKER = ".creating"

_DAMAGED_ADVICE = "restore it from a copy, or create the campaign again under a new URL"


#: Environment variables: seconds an object store (s3://) gets to accept a connection and
#: to answer one request; a store that takes longer is refused with a clear message.
S3_CONNECT_TIMEOUT_ENV, S3_READ_TIMEOUT_ENV = "MPC_FACTORY_S3_CONNECT_TIMEOUT", "MPC_FACTORY_S3_READ_TIMEOUT"
DEFAULT_S3_TIMEOUTS = (10.0, 30.0)


def _timeout_setting(name: str, default: float) -> float:
    raw = os.environ.get(name)
    if not raw:
        return default
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"{name}: must be a number of seconds, got {raw!r}") from None
    if not (math.isfinite(value) and 0 < value <= 3600):
        raise ValueError(f"{name}: must be in (0, 3600] seconds, got {raw!r}")
    return value


def with_timeouts(url: str, storage_options: dict | None) -> dict | None:
    """``storage_options`` with bounded connect and read timeouts for an s3:// URL (botocore
    waits a minute per attempt by default, and retries); given options win."""
    if not str(url).startswith(("s3://", "s3a://")):
        return storage_options or None
    options = dict(storage_options or {})
    config = dict(options.get("config_kwargs") or {})
    config.setdefault("connect_timeout", _timeout_setting(S3_CONNECT_TIMEOUT_ENV, DEFAULT_S3_TIMEOUTS[0]))
    config.setdefault("read_timeout", _timeout_setting(S3_READ_TIMEOUT_ENV, DEFAULT_S3_TIMEOUTS[1]))
    config.setdefault("retries", {"max_attempts": 2})
    options["config_kwargs"] = config
    return options


def _unreachable(error: BaseException) -> bool:
    try:
        from botocore.exceptions import (
            ConnectionClosedError,
            ConnectTimeoutError,
            EndpointConnectionError,
            ReadTimeoutError,
        )
    except ImportError:  # no S3 support installed
        return isinstance(error, (TimeoutError, ConnectionError))
    return isinstance(
        error,
        (
            TimeoutError,
            ConnectionError,
            ConnectTimeoutError,
            ReadTimeoutError,
            EndpointConnectionError,
            ConnectionClosedError,
        ),
    )


def _root_metadata(url: str, storage_options: dict | None) -> dict | None:
    """:func:`_inspect_root` within a deadline for object stores: one that accepts
    connections and never answers is refused in seconds, not after minutes of retries."""
    if not str(url).startswith(("s3://", "s3a://")):
        return _inspect_root(url, storage_options)
    config = (storage_options or {}).get("config_kwargs") or {}
    connect = float(config.get("connect_timeout", DEFAULT_S3_TIMEOUTS[0]))
    read = float(config.get("read_timeout", DEFAULT_S3_TIMEOUTS[1]))
    deadline = connect + 2 * read + 5.0
    outcome: queue.Queue = queue.Queue()

    def probe() -> None:
        try:
            outcome.put((True, _inspect_root(url, storage_options)))
        except BaseException as error:  # noqa: BLE001 - handed to the caller
            outcome.put((False, error))

    # A daemon thread: if the store never answers, the process may still exit.
    threading.Thread(target=probe, name=f"probe {url}", daemon=True).start()
    advice = (
        f"connect timeout {connect:g} s, read timeout {read:g} s ({S3_CONNECT_TIMEOUT_ENV}, "
        f"{S3_READ_TIMEOUT_ENV} or storage_options config_kwargs change them); nothing was written"
    )
    try:
        ok, value = outcome.get(timeout=deadline)
    except queue.Empty:
        raise StoreError(f"store: {url}: the object store did not answer within {deadline:g} s; {advice}") from None
    if ok:
        return value
    if _unreachable(value):
        raise StoreError(
            f"store: {url}: the object store is unreachable or silent "
            f"({type(value).__name__}: {' '.join(str(value).split())}); {advice}"
        ) from None
    raise value


def _inspect_root(url: str, storage_options: dict | None) -> dict | None:
    """The parsed root ``zarr.json`` of ``url``, or None when nothing is there yet.

    Refuses, naming the path and what is wrong, anything that is neither absent, an
    empty directory, nor a zarr v3 group whose metadata parses: this is what stands
    between a mistyped ``--store`` and a raw zarr, JSON or OS error.
    """
    fs, path = fsspec.core.url_to_fs(url, **(storage_options or {}))
    path = path.rstrip("/")
    metadata_path = f"{path}/{ROOT_METADATA}"
    if fs.isfile(path):
        raise StoreError(
            f"store: {url} is a file, not a store directory; give a new path "
            "(it will be created) or an existing campaign store"
        )
    try:
        raw = fs.cat_file(metadata_path)
    except (FileNotFoundError, NotADirectoryError):
        if fs.exists(f"{path}/{CREATING_MARKER}"):
            return None  # a creation cut off before its root metadata: not created yet
        if fs.isdir(path) and fs.ls(path, detail=False):
            raise StoreError(
                f"store: {url} is a directory that is not a campaign store "
                f"(it has no {ROOT_METADATA}); give a new path (it will be created) "
                "or an existing campaign store"
            ) from None
        return None
    where = f"{url.rstrip('/')}/{ROOT_METADATA}"
    try:
        metadata = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise StoreError(
            f"store: {url} is damaged: its metadata file {where} is not valid JSON ({error}); {_DAMAGED_ADVICE}"
        ) from None
    if not isinstance(metadata, dict) or metadata.get("zarr_format") != 3 or metadata.get("node_type") != "group":
        raise StoreError(
            f"store: {url} is damaged or not a campaign store: {where} is not the "
            f"metadata of a zarr v3 group; {_DAMAGED_ADVICE}"
        )
    return metadata


@dataclass(frozen=True)
class ChunkResults:
    """Numeric results of one chunk of scenarios, in scenario order."""

    x: np.ndarray  # (n, N+1, n_x)
    u: np.ndarray  # (n, N, n_u)
    y: np.ndarray  # (n, N+1, n_y)
    cost: np.ndarray
    status: np.ndarray  # int8 codes of storage.schema
    iterations: np.ndarray
    solve_time: np.ndarray
    attempts: np.ndarray
    ipopt_status: np.ndarray
    start: np.ndarray  # index of the winning initial guess, -1 when rescued or failed
    start_cost_spread: np.ndarray  # max - min cost over the starts that succeeded
    #: The scenarios' plan as the solver drew it (``plants.sampling.ScenarioDraws``);
    #: None: :meth:`TrajectoryStore.write_chunk` draws it again from (seed, id).
    draws: ScenarioDraws | None = None


def _relabel_variables(spec: CampaignSpec, applied: np.ndarray | None) -> dict:
    """A relabel store's own variables, from the cloud's applied inputs (checked against
    the config's digest: the store must hold the inputs its config names)."""
    relabel = spec.relabelling
    if relabel is None:
        if applied is not None:
            raise ValueError("applied: only a relabel campaign stores applied inputs")
        return {}
    expected = (relabel.cloud_size, spec.horizon, spec.plant.n_u)
    if applied is None or np.shape(applied) != expected:
        raise ValueError(
            f"applied: a relabel campaign needs the cloud's applied inputs of shape "
            f"{expected}, got {None if applied is None else np.shape(applied)}"
        )
    if applied_digest(applied) != relabel.applied_digest:
        raise ValueError("applied: these inputs do not match relabel.applied_digest of the config")
    rows = relabel_rows(applied, relabel.switch_times)
    fixed = np.concatenate([rows.applied, np.full((spec.n_scenarios, 1, spec.plant.n_u), np.nan)], axis=1)
    return {
        "source_scenario": ("scenario", rows.source),
        "switch_time": ("scenario", rows.switch_time.astype(np.int32)),
        "applied_u": (("scenario", "time", "input"), fixed),
    }


def _template(spec: CampaignSpec, chunk_size: int, applied: np.ndarray | None = None) -> tuple[xr.Dataset, dict]:
    """The store's Dataset (lazy: writing it writes metadata, the coordinates and a relabel
    store's own rows only) and its encoding: one shard per work unit of ``chunk_size``."""
    import dask.array as da
    import xarray as xr

    spec = spec.resolved()
    plant, grid = spec.plant, spec.grid
    n, horizon = spec.n_scenarios, grid.horizon
    relabel_variables = _relabel_variables(spec, applied)
    unit = min(chunk_size, n)
    read_chunk = schema.read_chunk_scenarios(unit)
    n_units = -(-n // unit)
    index = da.zeros((n_units, len(schema.INDEX_OUTCOMES)), dtype="i4", chunks=-1)
    unattempted = da.zeros((n_units,), dtype="i1", chunks=-1)
    ds = xr.Dataset(
        {
            **_scenario_variables(n, horizon, plant, unit),
            **relabel_variables,
            schema.WORK_UNIT_INDEX: (("work_unit", "outcome"), index),
            schema.UNATTEMPTED_MARKS: ("work_unit", unattempted),
        },
        coords={
            "scenario": np.arange(n, dtype=np.int64),
            "time": np.arange(horizon + 1) * grid.dt,
            "state": np.array(plant.state_names, dtype=object),
            "input": np.array(plant.input_names, dtype=object),
            "output": np.array(plant.output_names, dtype=object),
            "param": np.array(plant.param_names, dtype=object),
            "outcome": np.array(schema.INDEX_OUTCOMES, dtype=object),
        },
        attrs={
            "title": f"mpc-data-factory campaign of {plant.name}",
            "model": plant.name,
            "schema_version": schema.SCHEMA_VERSION,
            "store_layout": schema.STORE_LAYOUT,
            "campaign_config": spec.to_json(),
            "written_by": json.dumps(schema.writer_versions(), sort_keys=True),
            "chunk_size": unit,
            "read_chunk_size": read_chunk,
        },
    )
    _describe(ds)
    if relabel_variables:
        _describe_relabel(ds, plant.name)
    return ds, _encoding(ds, unit, read_chunk)


def _encoding(ds: xr.Dataset, unit: int, read_chunk: int) -> dict:
    """Every per-scenario variable in shards of one work unit, read in inner chunks of
    ``read_chunk``; the index one object per unit (its writer's own, so no two writers
    share one); fill values that read as "not written yet"."""
    encoding: dict[str, dict] = {
        str(name): {"chunks": (read_chunk, *variable.shape[1:]), "shards": (unit, *variable.shape[1:])}
        for name, variable in ds.data_vars.items()
        if variable.dims[0] == "scenario"
    }
    # Keys "c.<unit>.0", all in one folder: planning lists one folder, not one per unit.
    encoding[schema.WORK_UNIT_INDEX] = {
        "chunks": (1, len(schema.INDEX_OUTCOMES)),
        "chunk_key_encoding": {"name": "default", "separator": "."},
    }
    encoding[schema.UNATTEMPTED_MARKS] = {"chunks": (1,), "chunk_key_encoding": {"name": "default", "separator": "."}}
    # A written start or w_redraws is >= 0: -1 says "not solved / not drawn yet".
    encoding["start"]["fill_value"] = -1
    encoding["w_redraws"]["fill_value"] = -1
    encoding["scenario"] = {"chunks": (min(ds.sizes["scenario"], schema.COORDINATE_CHUNK),)}
    return encoding


def _scenario_variables(n: int, horizon: int, plant: PlantModel, unit: int) -> dict:
    """Every per-scenario variable as a lazy fill value: the template writes their metadata
    only.  The plan (x0, w, w_redraws) is a pure function of (seed, scenario id), written
    by the work unit that solves it."""
    import dask.array as da

    # Lazy blocks of whole work units (xarray refuses blocks that split a shard), as few
    # as that allows: the graph is never computed, but building it is not free at 10^7.
    block = unit * max(1, schema.COORDINATE_CHUNK // unit)

    def lazy(shape, dtype, fill):
        return da.full(shape, fill, dtype=dtype, chunks=(block,) + shape[1:])

    return {
        "x": (("scenario", "time", "state"), lazy((n, horizon + 1, plant.n_x), "f8", np.nan)),
        "u": (("scenario", "time", "input"), lazy((n, horizon + 1, plant.n_u), "f8", np.nan)),
        "y": (("scenario", "time", "output"), lazy((n, horizon + 1, plant.n_y), "f8", np.nan)),
        "x0": (("scenario", "state"), lazy((n, plant.n_x), "f8", np.nan)),
        "w": (("scenario", "param"), lazy((n, plant.n_w), "f8", np.nan)),
        "w_redraws": ("scenario", lazy((n,), "i4", -1)),
        "cost": ("scenario", lazy((n,), "f8", np.nan)),
        "status": ("scenario", lazy((n,), "i1", schema.PENDING)),
        "iterations": ("scenario", lazy((n,), "i4", 0)),
        "solve_time": ("scenario", lazy((n,), "f8", np.nan)),
        "attempts": ("scenario", lazy((n,), "i1", 0)),
        "ipopt_status": ("scenario", lazy((n,), "i1", 0)),
        "start": ("scenario", lazy((n,), "i1", -1)),
        "start_cost_spread": ("scenario", lazy((n,), "f8", np.nan)),
    }


def _describe(ds: xr.Dataset) -> None:
    ds["time"].attrs.update(long_name="time", units="model time units")
    ds["x"].attrs.update(long_name="optimal state trajectory")
    ds["u"].attrs.update(long_name="optimal input, held on [t_k, t_k+1); NaN at the last time")
    ds["y"].attrs.update(long_name="measured output along the optimal trajectory")
    ds["x0"].attrs.update(long_name="sampled initial state (NaN until its work unit is written)")
    ds["w"].attrs.update(long_name="sampled (true) parameters")
    ds["w_redraws"].attrs.update(
        long_name="redraws of w until every w_i > 0 (normal truncated to w > 0); -1 until written"
    )
    ds["cost"].attrs.update(long_name="optimal cost J* of the re-simulated optimal inputs")
    ds["status"].attrs.update(schema.status_attrs())
    ds["iterations"].attrs.update(long_name="NLP solver iterations over all attempts")
    ds["solve_time"].attrs.update(long_name="wall seconds over all attempts", units="s")
    ds["attempts"].attrs.update(long_name="NLP solves over all starts and rescue attempts")
    ds["ipopt_status"].attrs.update(schema.ipopt_status_attrs())
    ds[schema.WORK_UNIT_INDEX].attrs.update(
        long_name="scenarios of each finished work unit by outcome, its commit mark (all zero: not done)"
    )
    ds[schema.UNATTEMPTED_MARKS].attrs.update(
        long_name="1: the work unit failed before any solve (its OCP could not be built); resumed until committed"
    )
    ds["start"].attrs.update(
        long_name="index in campaign_config.initial_guesses of the start whose optimum was "
        "kept (lowest cost); -1 when a rescue attempt solved it or it failed"
    )
    ds["start_cost_spread"].attrs.update(
        long_name="max - min optimal cost over the starts that succeeded (0 with one start)"
    )


def _describe_relabel(ds: xr.Dataset, plant_name: str) -> None:
    """A relabel store's own variables, and what its trajectories hold instead of optima."""
    ds.attrs["title"] = f"mpc-data-factory relabel campaign of {plant_name}"
    ds["source_scenario"].attrs.update(
        long_name="scenario of the relabel cloud (stream (seed, id) of x0, w) this row relabels"
    )
    ds["switch_time"].attrs.update(long_name="step k from which the inputs are optimal; before it, the controller's")
    ds["applied_u"].attrs.update(
        long_name="inputs the controller applied in closed loop: fixed in the OCP before "
        "switch_time, its first start after; NaN at the last time"
    )
    ds["start"].attrs.update(
        long_name="start whose optimum was kept: 0 the controller's continuation (applied_u), "
        "i > 0 campaign_config.initial_guesses[i - 1]; -1 when rescued or failed"
    )
    ds["x"].attrs.update(long_name="state trajectory: the controller's before switch_time, optimal after")
    ds["u"].attrs.update(long_name="input: the controller's before switch_time, optimal after; NaN at the last time")


def _check_chunk_size(chunk_size) -> None:
    # A bool is an int to Python: chunk_size=True would silently be 1.
    if isinstance(chunk_size, (bool, np.bool_)) or not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ValueError(f"chunk_size: must be an integer >= 1, got {chunk_size!r}")


def _write_template(where: str, ds: xr.Dataset, encoding: dict) -> None:
    with consolidating_quietly():
        ds.to_zarr(where, mode="w-", compute=False, zarr_format=3, encoding=encoding)


def renamed_into_place(path: str, write: Callable[[str], object]) -> None:
    """``write(temporary)`` fills a directory beside ``path``, then one rename puts it at
    ``path``: a write cut off leaves nothing there (its temporary directory goes too, unless
    the process was killed), and of two writers one rename wins while the other gets
    FileExistsError."""
    path = os.path.abspath(path)
    parent = os.path.dirname(path)
    os.makedirs(parent, exist_ok=True)
    building = os.path.join(parent, f".{os.path.basename(path)}.creating-{uuid.uuid4().hex[:12]}")
    try:
        write(building)
        try:
            os.rename(building, path)  # atomic; replaces an empty directory, never a full one
        except OSError as error:
            if error.errno in (errno.ENOTEMPTY, errno.EEXIST):
                raise FileExistsError(f"{path}: already exists; nothing was written") from None
            raise
    finally:
        shutil.rmtree(building, ignore_errors=True)


def _create_local(path: str, ds: xr.Dataset, encoding: dict) -> None:
    """The template, whole or not at all (:func:`renamed_into_place`)."""
    try:
        renamed_into_place(path, lambda where: _write_template(where, ds, encoding))
    except FileExistsError:
        raise FileExistsError(f"store: {os.path.abspath(path)} already holds a store; nothing was written") from None


def _create_remote(fs, path: str, ds: xr.Dataset, encoding: dict) -> None:
    """The template built in a local temporary directory, then uploaded: the marker
    first, the root metadata last with a conditional put (the first creator's wins)."""
    # A creation cut off before left part of the same template: it is written over (two
    # creators of different campaigns at once are kept apart by the lease, not here).
    fs.pipe_file(f"{path}/{CREATING_MARKER}", b"")
    with tempfile.TemporaryDirectory(prefix="mpc-factory-template-") as local:
        built = os.path.join(local, "store.zarr")
        _write_template(built, ds, encoding)
        files = sorted(
            os.path.relpath(os.path.join(folder, name), built) for folder, _, names in os.walk(built) for name in names
        )
        for name in files:
            if name != ROOT_METADATA:
                fs.put_file(os.path.join(built, name), f"{path}/{name}")
        with open(os.path.join(built, ROOT_METADATA), "rb") as handle:
            root = handle.read()
    try:
        fs.pipe_file(f"{path}/{ROOT_METADATA}", root, mode="create")
    except FileExistsError:
        raise FileExistsError(f"store: {path} already holds a store; nothing was written") from None
    fs.rm_file(f"{path}/{CREATING_MARKER}")


def _mismatch_message(url: str, stored: dict, given: dict) -> str:
    fields = sorted(set(stored) | set(given))
    diffs = [
        f"{name}: stored {stored.get(name)!r}, given {given.get(name)!r}"
        for name in fields
        if stored.get(name) != given.get(name)
    ]
    return (
        f"store {url} was made for another campaign ({'; '.join(diffs)}); "
        "nothing was written. Resume with the stored config or use a new store URL."
    )


def stored_array(group: zarr.Group, name: str) -> zarr.Array:
    """The array ``name`` of a store's group; a group of that name is damage, said so."""
    member = group[name]
    if not isinstance(member, zarr.Array):
        raise StoreError(f"store: {name} in {group.store} is a group, not an array; {_DAMAGED_ADVICE}")
    return member


def normalize_url(url) -> str:
    """``file://`` URLs become plain paths: zarr's local store creates directories,
    fsspec's local filesystem does not."""
    url = str(url)
    return url[len("file://") :] if url.startswith("file://") else url


def load_here(dataset: xr.Dataset) -> xr.Dataset:
    """``dataset.load()`` read in this thread.  Inside a Dask worker task (or a flow whose
    cluster client is current) dask would hand the read to the cluster, where it queues
    behind the other workers' long tasks: a baselines run sat on one worker of two that way."""
    return dataset.load(scheduler="synchronous")


class TrajectoryStore:
    """Handle on one campaign store; cheap to create, holds no open arrays."""

    def __init__(self, url: str, storage_options: dict | None = None):
        self.url = normalize_url(url)
        self.storage_options = with_timeouts(self.url, storage_options)
        if _root_metadata(self.url, self.storage_options) is None:
            raise FileNotFoundError(f"store: no campaign store at {self.url}")
        try:
            group = zarr.open_group(self.url, mode="r", storage_options=self.storage_options)
        except (FileNotFoundError, zarr.errors.GroupNotFoundError) as error:
            raise FileNotFoundError(f"store: no campaign store at {self.url}") from error
        attrs: dict[str, Any] = dict(group.attrs)  # JSON values, checked where they are read
        if "campaign_config" not in attrs:
            raise StoreError(
                f"store: {self.url} is not a complete mpc-data-factory store "
                "(no campaign_config attribute; its creation was interrupted or it is foreign)"
            )
        where = f"{self.url.rstrip('/')}/{ROOT_METADATA}"
        try:
            self.spec = CampaignSpec.from_stored_json(attrs["campaign_config"])
            self.chunk_size = int(attrs["chunk_size"])
            #: 1: a schema <= 3 store's layout (no attribute); 2: shards and an index (schema.py).
            self.layout = int(attrs.get("store_layout", 1))
        except (ValueError, KeyError, TypeError) as error:
            summary = str(error).splitlines()[0] if str(error) else type(error).__name__
            raise StoreError(
                f"store: {self.url} is damaged: the campaign_config, chunk_size or store_layout attribute in "
                f"{where} does not parse ({summary}); {_DAMAGED_ADVICE}"
            ) from None
        # The contract's core (docs/architecture.md, the store contract), not every result variable: a store of an older
        # schema lacks newer ones, and stays readable.
        missing = [name for name in ("x", "u", "y", "x0", "w", "cost", "status") if name not in group]
        if missing:
            raise StoreError(
                f"store: {self.url} is damaged: {where} lists no {', '.join(missing)} array; {_DAMAGED_ADVICE}"
            )
        self.attrs = attrs
        self._writable: dict[str, zarr.Array] = {}
        self._writable_group: zarr.Group | None = None

    # -- creation ------------------------------------------------------------------

    @staticmethod
    def exists(url: str, storage_options: dict | None = None) -> bool:
        """Whether ``url`` holds a store; False where a new one may be created (nothing
        there, or an empty directory).  Raises :class:`StoreError` for anything else."""
        url = normalize_url(url)
        return _root_metadata(url, with_timeouts(url, storage_options)) is not None

    @classmethod
    def create(
        cls,
        url: str,
        spec: CampaignSpec,
        chunk_size: int,
        storage_options: dict | None = None,
        applied: np.ndarray | None = None,
    ) -> TrajectoryStore:
        """Write the template of ``spec``; refuses to touch an existing store.  A relabel
        campaign also needs ``applied``, the cloud's applied inputs (C, N, n_u)."""
        _check_chunk_size(chunk_size)
        if cls.exists(url, storage_options):
            raise FileExistsError(f"store: {normalize_url(url)} already holds a store; nothing was written")
        ds, encoding = _template(spec, chunk_size, applied)
        target = normalize_url(url)
        fs, path = fsspec.core.url_to_fs(target, **(with_timeouts(target, storage_options) or {}))
        if isinstance(fs, LocalFileSystem):
            _create_local(path, ds, encoding)
        else:
            _create_remote(fs, path.rstrip("/"), ds, encoding)
        return cls(url, storage_options)

    @classmethod
    def open_existing(
        cls,
        url: str,
        spec: CampaignSpec,
        chunk_size: int,
        storage_options: dict | None = None,
    ) -> TrajectoryStore | None:
        """The store at ``url`` if it holds ``spec`` chunked by ``chunk_size``, None if there
        is none yet; anything else raises before any write (a mismatch, a file, damage)."""
        _check_chunk_size(chunk_size)
        if not cls.exists(url, storage_options):
            return None
        store = cls(url, storage_options)
        version = store.attrs.get("schema_version")
        if store.layout not in (1, schema.STORE_LAYOUT):
            raise StoreConfigMismatch(
                f"store_layout: store {store.url} has layout {store.layout}, this version writes "
                f"layouts 1 and {schema.STORE_LAYOUT}; nothing was written. Resume it with the "
                "version that wrote it or start a new store URL."
            )
        if version != schema.SCHEMA_VERSION:
            raise StoreConfigMismatch(
                f"schema_version: store {store.url} was written with schema {version}, this "
                f"version writes schema {schema.SCHEMA_VERSION} (another solver, other optima); "
                "nothing was written. It stays readable with xarray; resume it with the version "
                "that wrote it or start a new store URL."
            )
        stored = json.loads(store.attrs["campaign_config"])
        given = json.loads(spec.to_json())
        if stored != given:
            raise StoreConfigMismatch(_mismatch_message(store.url, stored, given))
        expected_chunk = min(chunk_size, spec.n_scenarios)
        if store.chunk_size != expected_chunk:
            raise StoreConfigMismatch(
                f"chunk_size: store {store.url} is chunked by {store.chunk_size} scenarios, "
                f"given {chunk_size}; nothing was written. Resume with --chunk-size "
                f"{store.chunk_size} or use a new store URL."
            )
        return store

    @classmethod
    def open_or_create(
        cls,
        url: str,
        spec: CampaignSpec,
        chunk_size: int,
        storage_options: dict | None = None,
        applied: np.ndarray | None = None,
    ) -> TrajectoryStore:
        """Open ``url`` for resuming ``spec``, or create it; a mismatch raises before any write."""
        store = cls.open_existing(url, spec, chunk_size, storage_options)
        if store is not None:
            return store
        try:
            return cls.create(url, spec, chunk_size, storage_options, applied)
        except FileExistsError:
            # Another creator won the race: its store, if it is this campaign's, is ours too.
            store = cls.open_existing(url, spec, chunk_size, storage_options)
            if store is None:
                raise
            return store

    # -- reading -------------------------------------------------------------------

    def dataset(self) -> xr.Dataset:
        import xarray as xr

        return xr.open_zarr(self.url, storage_options=self.storage_options, zarr_format=3)

    def load(self) -> xr.Dataset:
        """The whole store in memory."""
        return load_here(self.dataset())

    def group(self) -> zarr.Group:
        """The store's zarr group, read-only: for readers that must see each chunk as
        written (a damage scan), where xarray would hide a chunk that does not decode."""
        return zarr.open_group(self.url, mode="r", storage_options=self.storage_options)

    def status(self) -> np.ndarray:
        return np.asarray(stored_array(self.group(), "status")[:])

    def solve_time_summary(self) -> dict[str, float]:
        """:func:`storage.schema.solve_time_summary` of the stored solve times."""
        group = self.group()
        return schema.solve_time_summary(stored_array(group, "status")[:], stored_array(group, "solve_time")[:])

    @property
    def n_scenarios(self) -> int:
        return self.spec.n_scenarios

    def chunk_bounds(self, chunk_index: int) -> tuple[int, int]:
        n_chunks = self.n_chunks
        if not 0 <= chunk_index < n_chunks:
            raise ValueError(f"chunk_index: must be in [0, {n_chunks - 1}], got {chunk_index}")
        start = chunk_index * self.chunk_size
        return start, min(start + self.chunk_size, self.n_scenarios)

    @property
    def n_chunks(self) -> int:
        return -(-self.n_scenarios // self.chunk_size)

    def relabel_inputs(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray] | None:
        """A relabel store's (applied inputs (n, N, n_u), switch times (n,)) of the
        scenarios [start, stop); None for a plain campaign."""
        if self.spec.relabelling is None:
            return None
        group = zarr.open_group(self.url, mode="r", storage_options=self.storage_options)
        horizon = self.spec.grid.horizon
        return (
            np.asarray(stored_array(group, "applied_u")[start:stop])[:, :horizon],
            np.asarray(stored_array(group, "switch_time")[start:stop]).astype(np.int64),
        )

    @property
    def read_chunk_size(self) -> int:
        """Scenarios per stored (inner) chunk: what a reader decodes at least."""
        return int(self.attrs.get("read_chunk_size", self.chunk_size))

    def scenario_draws(self, start: int, stop: int) -> ScenarioDraws:
        """The plan (x0, w, redraws) of scenarios [start, stop): a pure function of the
        campaign's seed and the scenario ids, computed, never read."""
        spec = self.spec.resolved()
        ids = spec.draw_ids(np.arange(start, stop))
        return draw_scenarios(spec.plant, spec.seed, ids, nominal_w=spec.nominal_w, w_sigma=spec.grid.w_sigma)

    def done_chunks(self) -> set[int]:
        """Chunks (work units) whose commit mark is written.  Layout 2: one listing of the
        index's objects (one per finished unit), reading no scenario's data."""
        if self.layout == 1:
            return set(range(self.n_chunks)) - set(self.pending_chunks())
        return self._listed_units(schema.WORK_UNIT_INDEX)

    def _listed_units(self, array: str) -> set[int]:
        """Units with an object of the per-unit array ``array`` (keys "c.<unit>[.0]" beside
        its zarr.json: one flat listing)."""
        fs, path = fsspec.core.url_to_fs(self.url, **(self.storage_options or {}))
        folder = f"{path.rstrip('/')}/{array}"
        fs.invalidate_cache(folder)  # s3fs caches listings: other writers commit meanwhile
        try:
            listed = fs.ls(folder, detail=False)
        except FileNotFoundError:  # an array never written to has no folder on an object store
            return set()
        names = (name.rstrip("/").rsplit("/", 1)[-1] for name in listed)
        return {int(name.split(".")[1]) for name in names if name.startswith("c.")}

    def pending_chunks(self) -> list[int]:
        """Chunks with work left to resume: a pending scenario (layout 1), or no commit mark
        (layout 2); in both, a chunk that failed before any attempt (:meth:`mark_not_attempted`)."""
        if self.layout == 1:
            status = self.status()
            attempts = np.asarray(stored_array(self.group(), "attempts")[:])
            unsolved = (status == schema.PENDING) | ((status == schema.FAILED) & (attempts == 0))
            return [index for index in range(self.n_chunks) if np.any(unsolved[slice(*self.chunk_bounds(index))])]
        done = self.done_chunks()
        return [index for index in range(self.n_chunks) if index not in done]

    def counts(self) -> dict[str, int]:
        """Scenarios by status; layout 2 reads the index of the finished units only (and
        counts a unit that failed before any attempt as failed until it is committed)."""
        if self.layout == 1:
            status = self.status()
            return {meaning: int(np.sum(status == code)) for code, meaning in enumerate(schema.STATUS_MEANINGS)}
        done = self.done_chunks()
        committed = np.array(sorted(done), dtype=np.int64)
        totals = np.zeros(len(schema.INDEX_OUTCOMES), dtype=np.int64)
        if committed.size:
            index = stored_array(self.group(), schema.WORK_UNIT_INDEX)
            totals = np.asarray(index.get_orthogonal_selection((committed, slice(None)))).sum(axis=0)
        by_outcome = dict(zip(schema.INDEX_OUTCOMES, (int(total) for total in totals), strict=True))
        unattempted = self._listed_units(schema.UNATTEMPTED_MARKS) - done
        failed_early = sum(stop - start for start, stop in map(self.chunk_bounds, unattempted))
        by_outcome["failed"] += failed_early
        return {"pending": self.n_scenarios - int(totals.sum()) - failed_early, **by_outcome}

    # -- writing -------------------------------------------------------------------

    def mark_not_attempted(self, chunk_index: int, fence=None) -> None:
        """Record that chunk ``chunk_index`` failed before any solve (its OCP could not be
        built): ``attempts`` 0, then ``status`` failed, then (layout 2) the unit's mark; the
        data keep their fill values.  It counts as failed, and a resume solves it again
        (:meth:`pending_chunks`): layout 2 writes no index entry, the commit mark."""
        import xarray as xr

        start, stop = self.chunk_bounds(chunk_index)
        region = {"scenario": slice(start, stop)}
        for name, code in (("attempts", 0), ("status", schema.FAILED)):
            if fence is not None:
                fence.check(f"marking chunk {chunk_index} failed")
            mark = xr.Dataset({name: ("scenario", np.full(stop - start, code, dtype="i1"))})
            with consolidating_quietly():
                mark.to_zarr(self.url, region=region, storage_options=self.storage_options, zarr_format=3)
        if self.layout != 1:
            group = zarr.open_group(self.url, mode="r+", storage_options=self.storage_options)
            stored_array(group, schema.UNATTEMPTED_MARKS)[chunk_index] = 1

    def write_chunk(self, chunk_index: int, results: ChunkResults, fence=None) -> None:
        """Write one chunk's results: data first, ``status`` next, then (layout 2) the
        unit's index entry, the commit mark planning reads.  Each write covers whole
        shards of this chunk only, so writers of different chunks never share an object.
        With a ``fence`` (:class:`storage.lease.Fence`), each write first checks that this
        writer still holds the store's lease, and raises ``LeaseLost`` if not."""
        start, stop = self.chunk_bounds(chunk_index)
        n = stop - start
        horizon = self.spec.grid.horizon
        if results.x.shape[:2] != (n, horizon + 1):
            raise ValueError(
                f"results: chunk {chunk_index} holds {n} scenarios of {horizon + 1} times, "
                f"got x of shape {results.x.shape}"
            )
        data = _results_variables(results, horizon)
        if self.layout != 1:  # layout 1 wrote the plan at creation
            draws = results.draws if results.draws is not None else self.scenario_draws(start, stop)
            if not np.array_equal(draws.scenario, self.spec.draw_ids(np.arange(start, stop))):
                raise ValueError(f"results.draws: drawn for other scenarios than chunk {chunk_index}'s")
            data |= {"x0": draws.x0, "w": draws.w, "w_redraws": draws.w_redraws}
        status = np.asarray(results.status, dtype="i1")
        rows = slice(start, stop)
        if fence is not None:
            fence.check(f"writing chunk {chunk_index}")
        # Straight into the arrays, each write whole shards of this unit: the bytes xarray's region
        # write gave, without its per-call store opening and encoding, and all of them at once.
        _write_together([(self._array_to_write(name), values) for name, values in data.items()], rows)
        if fence is not None:
            fence.check(f"marking chunk {chunk_index} done")
        _write_together([(self._array_to_write("status"), status)], rows)
        if self.layout == 1 or np.any(status == schema.PENDING):
            return  # a unit with a pending scenario stays to do
        if fence is not None:
            fence.check(f"committing chunk {chunk_index}")
        codes = (schema.SOLVED, schema.SOLVED_ON_FALLBACK, schema.FAILED)
        counts = np.asarray([[int(np.sum(status == code)) for code in codes]])
        _write_together([(self._array_to_write(schema.WORK_UNIT_INDEX), counts)], slice(chunk_index, chunk_index + 1))

    def _array_to_write(self, name: str) -> zarr.Array:
        """The array ``name``, opened for writing once per handle: a worker keeps its handle
        for every chunk of a fenced run, and opening the group and its arrays for each chunk
        cost as much as the chunk's writes (its metadata does not change after creation)."""
        if name not in self._writable:
            if self._writable_group is None:
                self._writable_group = zarr.open_group(
                    self.url, mode="r+", storage_options=self.storage_options, zarr_format=3
                )
            self._writable[name] = stored_array(self._writable_group, name)
        return self._writable[name]


def _write_together(writes: list[tuple[zarr.Array, np.ndarray]], rows: slice) -> None:
    """Each ``(array, values)`` written at ``rows``, concurrently, in one call of zarr's event
    loop: one ``array[rows] = values`` after the other waited for the loop once each, the
    largest share of a small chunk's write (benchmarks/store_layout.py --fill).  Every write
    has ended when this returns, so what the caller writes next (the commit marks) follows
    all of them."""

    async def write_all() -> None:
        await asyncio.gather(
            *(array.async_array.setitem(rows, np.asarray(values, dtype=array.dtype)) for array, values in writes)
        )

    sync(write_all())


def _results_variables(results: ChunkResults, horizon: int) -> dict[str, np.ndarray]:
    """A chunk's results as the store's variables (``u`` padded with NaN at the last time)."""
    n = results.x.shape[0]
    u_full = np.full((n, horizon + 1, results.u.shape[2]), np.nan)
    u_full[:, :horizon] = results.u
    return {
        "x": np.asarray(results.x, dtype="f8"),
        "u": u_full,
        "y": np.asarray(results.y, dtype="f8"),
        "cost": np.asarray(results.cost, dtype="f8"),
        "iterations": np.asarray(results.iterations, dtype="i4"),
        "solve_time": np.asarray(results.solve_time, dtype="f8"),
        "attempts": np.asarray(results.attempts, dtype="i1"),
        "ipopt_status": np.asarray(results.ipopt_status, dtype="i1"),
        "start": np.asarray(results.start, dtype="i1"),
        "start_cost_spread": np.asarray(results.start_cost_spread, dtype="f8"),
    }
