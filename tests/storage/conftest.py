import hashlib
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from flows.prefect_server import free_port
from optimal_control.campaign import CampaignSpec
from storage import schema
from storage.store import TrajectoryStore
from tasks.solving import solve_chunk

SMALL = dict(model="van_der_pol", n_scenarios=10, seed=4, horizon=20)
#: moto_server accepts any credentials; s3fs needs some.
CREDENTIALS = {"key": "testing", "secret": "testing"}


#: What the chunking itself decides, beside the arrays' chunk and shard shapes: these
#: attributes and the per-work-unit arrays (one row per unit).
CHUNKING_ATTRS = ("chunk_size", "read_chunk_size")


def without_chunking(dataset):
    """A store's Dataset less what its chunking decides: the stores of one campaign under
    any chunking are identical this way."""
    dataset = dataset.drop_vars([schema.WORK_UNIT_INDEX, schema.UNATTEMPTED_MARKS, "outcome"], errors="ignore")
    dataset.attrs = {name: value for name, value in dataset.attrs.items() if name not in CHUNKING_ATTRS}
    return dataset


def tree_digest(path) -> str:
    """Hash of every file under ``path``: proves that nothing was written."""
    digest = hashlib.sha256()
    for file in sorted(Path(path).rglob("*")):
        if file.is_file():
            digest.update(str(file.relative_to(path)).encode())
            digest.update(file.read_bytes())
    return digest.hexdigest()


@pytest.fixture(scope="session")
def small_spec():
    return CampaignSpec(**SMALL)


@pytest.fixture(scope="session")
def solved_store(tmp_path_factory, small_spec):
    """A fully solved small campaign (chunks of 4: 4 + 4 + 2 scenarios)."""
    url = str(tmp_path_factory.mktemp("stores") / "vdp.zarr")
    store = TrajectoryStore.create(url, small_spec, chunk_size=4)
    for chunk in range(store.n_chunks):
        solve_chunk(url, chunk)
    return store


@pytest.fixture(scope="module")
def s3_endpoint(tmp_path_factory):
    port = free_port()
    log = open(tmp_path_factory.mktemp("s3") / "moto.log", "wb")
    process = subprocess.Popen(
        [str(Path(sys.executable).parent / "moto_server"), "-H", "127.0.0.1", "-p", str(port)],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    endpoint = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while True:
        try:
            urllib.request.urlopen(endpoint, timeout=1)
            break
        except OSError:
            if time.monotonic() > deadline or process.poll() is not None:
                raise RuntimeError("moto_server did not start") from None
            time.sleep(0.2)
    try:
        yield endpoint
    finally:
        process.terminate()
        process.wait(timeout=10)
        log.close()


@pytest.fixture(scope="module")
def bucket(s3_endpoint):
    import s3fs

    fs = s3fs.S3FileSystem(client_kwargs={"endpoint_url": s3_endpoint}, **CREDENTIALS)
    fs.mkdir("campaigns")
    return {"client_kwargs": {"endpoint_url": s3_endpoint}, **CREDENTIALS}


class StoreLocation:
    """Where a test's stores live: a local directory or a bucket of the local S3 server."""

    def __init__(self, kind: str, root: str, storage_options: dict | None):
        self.kind, self.root, self.storage_options = kind, root, storage_options

    def url(self, name: str) -> str:
        return f"{self.root}/{name}.zarr"


@pytest.fixture(params=["local", "s3"])
def location(request, tmp_path):
    """One suite over every place a store may live (as xarray's ZarrBase runs one suite
    over several stores): local disk, then the moto S3 server."""
    if request.param == "local":
        return StoreLocation("local", str(tmp_path), None)
    bucket = request.getfixturevalue("bucket")
    return StoreLocation("s3", f"s3://campaigns/{request.node.name.replace('[', '-').rstrip(']')}", bucket)
