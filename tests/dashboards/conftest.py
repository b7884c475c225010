import shutil

import pytest

from optimal_control.campaign import CampaignSpec

SPEC = dict(model="van_der_pol", n_scenarios=6, seed=0, horizon=20)
CHUNK = 3
#: The sweep grid of the factory root: 2 x 2 cells of one learner and seed.
GRID = {"M": (2, 4), "m": (3, 6), "n_q": 12, "learner": "rf_classifier", "seed": 0}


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


def make_factory_root(root, validation_stores):
    """What ``mpc-factory reproduce`` leaves, at toy size: ``stores/`` with the training,
    ideal and nominal van der Pol campaigns (horizon 20, 16 / 8 / 8 scenarios) and
    ``results/`` with a swept 2 x 2 (M, m) grid (cell records and sweep.zarr)."""
    from storage.results import cell_key, save_cell, write_results
    from tasks.sweeping import run_cell, sweep_context

    stores = root / "stores"
    stores.mkdir(parents=True)
    urls = {}
    for name, url in validation_stores.items():
        shutil.copytree(url, stores / f"{name}.zarr")
        urls[name] = str(stores / f"{name}.zarr")
    context = sweep_context(urls["train"], urls["ideal"], urls["nominal"], "pad")
    records = []
    for M in GRID["M"]:
        for m in GRID["m"]:
            cell = {"M": M, "m": m, "n_q": GRID["n_q"], "learner": GRID["learner"], "seed": GRID["seed"]}
            record = run_cell(urls["train"], urls["ideal"], urls["nominal"], cell, context=context)
            save_cell(root / "results", cell_key(context, cell), record)
            records.append(record)
    write_results(root / "results", records)
    return root, records


@pytest.fixture(scope="session")
def factory_root(tmp_path_factory, validation_stores):
    return make_factory_root(tmp_path_factory.mktemp("factory"), validation_stores)
