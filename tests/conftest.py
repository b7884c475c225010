import subprocess

import pytest

import flows  # noqa: F401 - its environment defaults, before anything imports Prefect or Dask


@pytest.fixture(scope="session")
def reactor():
    from plants.model import get_model

    return get_model("parallel_reactor")


@pytest.fixture(scope="session")
def cstr():
    from plants.model import get_model

    return get_model("cstr")


@pytest.fixture(scope="session")
def van_der_pol():
    from plants.model import get_model

    return get_model("van_der_pol")


def make_store(root, name, **fields):
    """A solved van der Pol campaign (horizon 20), solved in this process."""
    from optimal_control.campaign import CampaignSpec
    from storage.store import TrajectoryStore
    from tasks.solving import solve_chunk

    spec = CampaignSpec(model="van_der_pol", horizon=20, **fields)
    store = TrajectoryStore.create(str(root / f"{name}.zarr"), spec, chunk_size=8)
    for chunk in store.pending_chunks():
        solve_chunk(store.url, chunk)
    return store.url


@pytest.fixture(scope="session")
def validation_stores(tmp_path_factory):
    """Training, ideal and nominal campaigns of the small plant (no Prefect)."""
    root = tmp_path_factory.mktemp("sweep-stores")
    return {
        "train": make_store(root, "train", n_scenarios=16, seed=1),
        "ideal": make_store(root, "ideal", n_scenarios=8, seed=101),
        "nominal": make_store(root, "nominal", n_scenarios=8, seed=101, nominal_w=True),
    }


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MB tmpfs (needs root; skipped where mounting is not permitted)."""
    mount = tmp_path / "small"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)
