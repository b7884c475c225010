import subprocess
from pathlib import Path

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


#: Fixtures that start a Prefect server, a Dask cluster of processes, Slurm or an
#: ``mpc-factory serve``: a test that uses one of them, directly or through another
#: fixture, is slow.
SLOW_FIXTURES = frozenset({"prefect_server", "reference_run", "served", "dask_cluster", "slurm"})

#: Modules whose every test runs the CLI, a server, a reproduce or a benchmark in a subprocess.
SLOW_MODULES = frozenset(
    {
        "flows/test_bare_dask.py",
        "flows/test_first_run.py",
        "flows/test_hopeless.py",
        "flows/test_killed_cli.py",
        "flows/test_pipe_stops.py",
        "flows/test_stops.py",
        "optimal_control/test_solver_benchmarks.py",
        "storage/test_creation.py",
        "storage/test_fencing.py",
    }
)

#: The tests of other modules that run a subprocess CLI or server (module path, test name).
SLOW_TESTS = frozenset(
    {
        ("dashboards/test_cli.py", "test_dashboard_serves_on_its_port_and_refuses_websockets_of_other_origins"),
        ("flows/test_generate.py", "test_cli_help_lists_every_flag_with_its_default"),
        ("flows/test_generate.py", "test_cli_rejects_bad_values_naming_the_field"),
        ("storage/test_lease.py", "test_a_cli_run_on_a_store_in_use_is_refused_and_the_store_is_unchanged"),
        ("storage/test_lease.py", "test_two_concurrent_cli_runs_one_solves_the_other_writes_nothing"),
    }
)

TESTS = Path(__file__).parent


def is_slow(item: pytest.Item) -> bool:
    """Whether a test starts a Prefect server, Slurm, Chromium, a subprocess CLI or a reproduce."""
    module = item.path.relative_to(TESTS).as_posix()
    return (
        bool(SLOW_FIXTURES.intersection(getattr(item, "fixturenames", ())))
        or item.get_closest_marker("browser") is not None
        or module in SLOW_MODULES
        or (module, getattr(item, "originalname", item.name)) in SLOW_TESTS
    )


def pytest_collection_modifyitems(config, items):
    """The ``slow`` marker is set here, for every test the rule above names, so that
    ``-m "not slow"`` is the quick subset without each test having to remember it."""
    for item in items:
        if is_slow(item) and item.get_closest_marker("slow") is None:
            item.add_marker(pytest.mark.slow)
