import hashlib
from pathlib import Path

import pytest

from optimal_control.campaign import CampaignSpec
from storage.store import TrajectoryStore
from tasks.solving import solve_chunk

SMALL = dict(model="van_der_pol", n_scenarios=10, seed=4, horizon=20)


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
