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


#: The tiny baselines stage of the factory root: the window feedbacks at this cell,
#: NMPCs re-solving every 10 steps (NLPs not compiled: the test's time is not theirs).
BASELINES_CELL = {"M": 2, "m": 6, "learner": "rf_classifier", "seed": 0}
BASELINES_SETTINGS = {"every": 10, "sigma_y": 1e-3, "mode": "per_horizon", "compile": False}


def make_baselines(root):
    """``<root>/baselines``, as the baselines flow writes it (its tasks' functions, in this
    process): every controller on the 8 validation scenarios in two chunks."""
    from storage.baselines import chunk_key, open_chunk, write_baselines
    from tasks.baselines import fit_feedbacks, run_chunk, usable_scenarios

    stores = {name: str(root / "stores" / f"{name}.zarr") for name in ("train", "ideal", "nominal")}
    out = root / "baselines"
    manifest = fit_feedbacks(stores["train"], stores["nominal"], str(out / "controllers"), **BASELINES_CELL)
    scenarios = usable_scenarios(stores["ideal"], stores["nominal"])
    context = {"fit": manifest["fit"], "settings": BASELINES_SETTINGS, "ideal": {"campaign_config": ""}}
    from storage.store import TrajectoryStore

    context["ideal"] = {"campaign_config": TrajectoryStore(stores["ideal"]).attrs["campaign_config"]}
    keys = []
    for chunk in (scenarios[:4], scenarios[4:]):
        key = chunk_key(context, chunk)
        run_chunk(stores["ideal"], stores["nominal"], chunk, manifest, BASELINES_SETTINGS, str(out), key, context)
        keys.append(key)
    return write_baselines(out, [open_chunk(out, key) for key in keys])


@pytest.fixture(scope="session")
def baselines_root(tmp_path_factory, factory_root):
    """The factory root with a baselines stage beside its stores and results."""
    source, records = factory_root
    root = tmp_path_factory.mktemp("factory-baselines")
    shutil.copytree(source, root, dirs_exist_ok=True)
    return root, records, make_baselines(root)
