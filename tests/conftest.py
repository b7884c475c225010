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
SLOW_FIXTURES = frozenset(
    {
        "prefect_server",
        "migrated_prefect_home",
        "reference_run",
        "served",
        "dask_cluster",
        "slurm",
        # Fixtures that compute for ten seconds or more on a loaded 2-core machine.
        "cstr_reference",  # Radau on the sampled reactor distribution
        "factory_root",  # a sweep's cells, computed
        "baselines_root",  # every controller's closed loops
    }
)

#: Modules whose every test runs the CLI, a server, a reproduce or a benchmark in a subprocess.
SLOW_MODULES = frozenset(
    {
        "flows/test_bare_dask.py",
        "flows/test_cli_startup.py",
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
        ("storage/test_store.py", "test_plain_xarray_opens_the_store_lazily_without_the_project"),
        ("storage/test_object_store_timeouts.py", "test_the_generate_cli_says_so_in_one_line"),
        ("flows/test_generate.py", "test_workers_get_the_environment_of_the_cluster_start"),
    }
)

#: Tests that compute for six seconds or more on a loaded 2-core machine (``pytest
#: --durations=40 -m "not slow"`` lists them): out of the quick subset, in the whole suite.
HEAVY_TESTS = frozenset(
    {
        ("closed_loop/test_baselines.py", "test_chunks_give_the_costs_of_one_batch"),
        ("closed_loop/test_controllers.py", "test_certainty_equivalence_nmpc_learns_w_from_the_outputs"),
        ("closed_loop/test_controllers.py", "test_with_w0_the_replay_and_the_nmpc_equal_the_ideal"),
        ("closed_loop/test_estimation.py", "test_the_estimator_recovers_state_and_parameters_from_noise_free_outputs"),
        ("dashboards/test_app.py", "test_a_campaign_of_100000_scenarios_shows_without_reading_its_trajectories"),
        ("dashboards/test_app.py", "test_dashboard_refreshes_when_the_store_changes"),
        ("learning/test_learners.py", "test_the_other_classifiers_learn_a_separable_law_and_round_trip_through_export"),
        ("learning/test_learners.py", "test_forest_fits_do_not_depend_on_threads_and_predict_in_one_order"),
        ("learning/test_learners.py", "test_fit_controller_scores_do_not_depend_on_threads"),
        ("optimal_control/test_ocp.py", "test_multistart_keeps_the_lowest_cost_and_records_the_spread"),
        ("plants/test_discretization.py", "test_reactor_discretization_matches_radau_on_sampled_distribution"),
        ("plants/test_discretization.py", "test_van_der_pol_discretization_matches_radau"),
        ("storage/test_check.py", "test_stored_inputs_outside_the_bounds_and_tampered_states_are_found"),
        ("storage/test_check.py", "test_a_good_store_passes_and_its_trajectories_match_radau"),
        ("storage/test_object_store_timeouts.py", "test_an_object_store_that_does_not_answer_is_refused_in_seconds"),
        ("storage/test_s3.py", "test_a_campaign_written_anywhere_reads_back_identically"),
        (
            "storage/test_store_properties.py",
            "test_chunks_written_by_many_writers_in_any_order_give_the_store_written_in_order",
        ),
        ("storage/test_training_properties.py", "test_any_chunking_and_any_window_give_the_direct_slice"),
        ("tasks/test_sweeping.py", "test_a_cell_equals_a_direct_computation_and_solves_nothing"),
        ("tasks/test_sweeping.py", "test_held_out_and_split_scores_change_only_the_accuracies"),
        ("tasks/test_sweeping.py", "test_the_past_inputs_variant_equals_a_direct_computation"),
    }
)

TESTS = Path(__file__).parent


def is_slow(item: pytest.Item) -> bool:
    """Whether a test starts a Prefect server, Slurm, Chromium, a subprocess CLI or a
    reproduce, or computes for several seconds."""
    module = item.path.relative_to(TESTS).as_posix()
    return (
        bool(SLOW_FIXTURES.intersection(getattr(item, "fixturenames", ())))
        or item.get_closest_marker("browser") is not None
        or module in SLOW_MODULES
        or (module, getattr(item, "originalname", item.name)) in SLOW_TESTS | HEAVY_TESTS
    )


def pytest_collection_modifyitems(config, items):
    """The ``slow`` marker is set here, for every test the rule above names, so that
    ``-m "not slow"`` is the quick subset without each test having to remember it."""
    for item in items:
        if is_slow(item) and item.get_closest_marker("slow") is None:
            item.add_marker(pytest.mark.slow)
