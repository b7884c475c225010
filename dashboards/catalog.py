"""What the dashboard finds under its root: campaign stores and sweep results.

A campaign store is a directory ending in ``.zarr``; a sweep's results directory is
one holding ``sweep.zarr`` (and its ``cells/`` records). Both are found up to
``MAX_DEPTH`` levels below the root (``runs/reproduce/stores/train.zarr``,
``runs/reproduce/results``) without ever listing the inside of a ``.zarr`` directory,
whose chunk files may number millions. The root is ``$MPC_FACTORY_STORE_ROOT``
(``storage.settings.STORE_ROOT_ENV``), ``runs/`` when unset; any fsspec URL works.
"""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np
import xarray as xr

from storage import schema
from storage.settings import STORE_ROOT_ENV

DEFAULT_STORE_ROOT = "runs/"
MAX_DEPTH = 3


def store_root(root: str | None = None) -> str:
    """The given root, else ``$MPC_FACTORY_STORE_ROOT``, else ``runs/``."""
    if root:
        return str(root)
    return os.environ.get(STORE_ROOT_ENV) or DEFAULT_STORE_ROOT


def _walk(root: str) -> tuple[list[str], list[str], list[str], list[str], list[str]]:
    from fsspec.core import url_to_fs

    fs, base = url_to_fs(str(root))
    base = base.rstrip("/")
    stores, results, baselines, certificates, deployables = [], [], [], [], []

    def visit(path: str, prefix: str, depth: int) -> None:
        try:
            entries = fs.ls(path, detail=True)
        except (FileNotFoundError, NotADirectoryError, PermissionError):
            return
        for entry in sorted(entries, key=lambda e: e["name"]):
            name = entry["name"].rstrip("/").rsplit("/", 1)[-1]
            if entry.get("type") != "directory":
                if name == schema.CERTIFICATE:
                    certificates.append(prefix.rstrip("/") or ".")
                elif name == schema.DEPLOYABLE_SUMMARY:
                    deployables.append(prefix.rstrip("/") or ".")
                continue
            relative = f"{prefix}{name}"
            if name == schema.RESULTS_STORE:
                results.append(prefix.rstrip("/") or ".")
            elif name == schema.BASELINES_STORE:
                baselines.append(prefix.rstrip("/") or ".")
            elif name.endswith(".zarr"):
                stores.append(relative)
            elif depth < MAX_DEPTH and not name.startswith("."):
                visit(entry["name"], relative + "/", depth + 1)

    visit(base, "", 1)
    return sorted(stores), sorted(results), sorted(baselines), sorted(certificates), sorted(deployables)


def listing(root: str) -> tuple[list[str], list[str], list[str]]:
    """Campaign stores, sweep results and baselines directories under ``root``, in one walk."""
    return _walk(root)[:3]


def list_stores(root: str) -> list[str]:
    """Campaign stores under ``root``, as paths relative to it, sorted. A missing root
    lists nothing."""
    return _walk(root)[0]


def list_results(root: str) -> list[str]:
    """Sweep results directories under ``root`` (``.`` for the root itself), sorted."""
    return _walk(root)[1]


def list_certificates(root: str) -> list[str]:
    """Directories under ``root`` holding a certify run's ``certificate.json``."""
    return _walk(root)[3]


def list_deployables(root: str) -> list[str]:
    """Directories under ``root`` holding a reproduce run's ``deployable.json``."""
    return _walk(root)[4]


def read_certificate(url: str) -> dict:
    """The ``certificate.json`` of the certify run at ``url``."""
    return _read_json(join(url, schema.CERTIFICATE))


def read_deployable(url: str) -> dict:
    """The deployable controller's summary (``deployable.json``) of the reproduce run at ``url``."""
    return _read_json(join(url, schema.DEPLOYABLE_SUMMARY))


def _read_json(url: str) -> dict:
    import fsspec

    with fsspec.open(url, "r") as file:
        return json.load(file)


def join(root: str, name: str) -> str:
    return str(root).rstrip("/") if name in ("", ".") else str(root).rstrip("/") + "/" + name


def campaign_name(store_name: str) -> str:
    """``runs/demo.zarr`` -> ``demo``."""
    base = str(store_name).rstrip("/").rsplit("/", 1)[-1]
    return base[: -len(".zarr")] if base.endswith(".zarr") else base


def open_campaign(url: str) -> xr.Dataset:
    """The store's Dataset, lazy: nothing but metadata and coordinates is read.

    Lazily indexed zarr arrays rather than dask ones (``chunks=None``): reading a
    variable is one concurrent zarr read instead of a task per chunk (0.2 s against
    0.9 s for the 1-D variables of 100 000 scenarios in 50 chunks), a selection of
    scenarios reads only their chunks, and ``cache=False`` keeps nothing read in memory
    beyond the figure that asked for it."""
    from storage.store import TrajectoryStore

    store = TrajectoryStore(url)  # refuses what is not a complete campaign store
    return xr.open_dataset(
        store.url, engine="zarr", zarr_format=3, chunks=None, cache=False, storage_options=store.storage_options
    )


def fingerprint(names: list[str], ds: xr.Dataset | None) -> str:
    """Changes when the listing or the selected store's status changes."""
    digest = hashlib.sha1("\n".join(names).encode())
    if ds is not None:
        digest.update(np.ascontiguousarray(np.asarray(ds["status"].values)).tobytes())
    return digest.hexdigest()


def store_problem(url: str) -> str | None:
    """Why the dashboard cannot show the store at ``url``, in one line; None when it can.
    Reads its metadata only: not a complete store, damaged metadata, a schema newer than
    this version writes, a model this process does not have (never imported to find out)."""
    from plants.model import ModelNotAvailable
    from storage.store import TrajectoryStore

    try:
        store = TrajectoryStore(url)
        version = store.attrs.get("schema_version")
        if isinstance(version, int) and version > schema.SCHEMA_VERSION:
            return (
                f"written with schema {version}, newer than this version's {schema.SCHEMA_VERSION}: "
                "open it with the version that wrote it"
            )
        _ = store.spec.plant  # a registered or trusted model; an untrusted module:attr is refused unimported
    except ModelNotAvailable as error:
        return " ".join(str(error).split())
    except Exception as error:  # noqa: BLE001 - whatever it is, this store alone is not shown
        return " ".join(str(error).split()) or type(error).__name__
    return None
