import pytest

from control.campaign import CampaignSpec

SPEC = dict(model="van_der_pol", n_scenarios=6, seed=0, horizon=20)
CHUNK = 3


def make_half_solved_store(url):
    """A 6-scenario van der Pol campaign, chunks of 3, with chunk 0 solved only."""
    from storage.store import TrajectoryStore
    from tasks.solving import solve_chunk

    store = TrajectoryStore.create(str(url), CampaignSpec(**SPEC), chunk_size=CHUNK)
    solve_chunk(store.url, 0)
    return store


@pytest.fixture(scope="module")
def half_solved(tmp_path_factory):
    root = tmp_path_factory.mktemp("stores")
    store = make_half_solved_store(root / "vdp_half.zarr")
    return root, store
