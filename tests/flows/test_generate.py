"""The generate flow on real components: a temporary Prefect server, Dask LocalClusters,
a ``dask scheduler`` with two ``dask worker`` processes, resume after a kill, the CLI."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
import zarr
from typer.testing import CliRunner
from xarray.testing import assert_identical

from flows.config import GenerateConfig
from flows.generate import PROGRESS_KEY, SUMMARY_KEY, generate, largest_first
from storage import schema
from storage.store import TrajectoryStore
from tasks.solving import solve_chunk, solve_scenarios
from tests.flows.conftest import SMALL, comparable
from tests.flows.hang_after_three_chunks import CHUNKS_BEFORE_HANG

BIN = Path(sys.executable).parent


def _client():
    from prefect.client.orchestration import get_client

    return get_client(sync_client=True)


def _artifacts(flow_run_id):
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId

    with _client() as client:
        return client.read_artifacts(
            artifact_filter=ArtifactFilter(flow_run_id=ArtifactFilterFlowRunId(any_=[flow_run_id]))
        )


def _task_run_names(flow_run_id, expected: int, timeout: float = 60.0) -> list[str]:
    """Names of the flow run's task runs (recorded from events: poll until they land);
    fails, saying so, if fewer than ``expected`` landed in ``timeout`` seconds, rather
    than handing a short list to an equality assert."""
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    deadline = time.monotonic() + timeout
    while True:
        with _client() as client:
            runs = client.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[flow_run_id])))
        names = sorted(run.name for run in runs)
        if len(names) >= expected:
            return names
        if time.monotonic() > deadline:
            pytest.fail(f"{len(names)} of {expected} task runs recorded after {timeout:.0f} s: {names}")
        time.sleep(0.5)


# -- (a) a flow run on the temporary server and a 2-worker LocalCluster --------------


def test_flow_fills_store_with_artifacts(reference_run):
    url, flow_run_id, summary = reference_run
    ds = xr.open_zarr(url)
    assert ds.sizes["scenario"] == 24
    assert summary["counts"]["pending"] == 0
    assert summary["counts"]["solved"] + summary["counts"]["solved_on_fallback"] == 24
    assert (ds.status.values != schema.PENDING).all()
    assert np.isfinite(ds.x.values).all()
    assert summary["chunks_pending"] == [0, 1, 2] == summary["chunks_solved"]
    assert summary["scenarios_solved"] == 24
    assert summary["cluster"] == "LocalCluster(2 workers x 1 thread)"
    quantiles = summary["solve_time"]
    assert quantiles["n"] == 24 and 0 < quantiles["q00"] <= quantiles["q50"] <= quantiles["q100"]

    artifacts = {artifact.key: artifact for artifact in _artifacts(flow_run_id)}
    assert artifacts[PROGRESS_KEY].type == "progress"
    assert float(artifacts[PROGRESS_KEY].data) == pytest.approx(100.0)
    markdown = artifacts[SUMMARY_KEY].data
    assert artifacts[SUMMARY_KEY].type == "markdown"
    assert url in markdown and "| solved | 24 |" in markdown and "q50" in markdown
    # one Prefect task for the run's chunks, each chunk a plain Dask task under it
    assert _task_run_names(flow_run_id, expected=1) == ["solve-3-chunks"]
    # both workers built their solver while the flow wrote the template
    assert len(summary["timings"]["warmup"]) == 2
    assert summary["timings"]["planned"] <= summary["timings"]["cluster_ready"] <= summary["wall_time"]


def test_other_chunking_and_worker_count_give_the_same_store(reference_run, tmp_path):
    url, _, _ = reference_run
    other = tmp_path / "other.zarr"
    summary = generate(GenerateConfig(**SMALL, store=str(other), chunk_size=5, workers=1))
    assert summary["n_chunks"] == 5 and summary["chunks_solved"] == [0, 1, 2, 3, 4]
    assert TrajectoryStore(str(other)).chunk_size == 5
    assert_identical(comparable(other), comparable(url))


def test_chunks_go_largest_first(tmp_path):
    """Only the short last chunk moves, to the end: it fills the gap while the others finish."""
    store = TrajectoryStore.create(str(tmp_path / "order.zarr"), GenerateConfig(**SMALL).campaign, chunk_size=5)
    assert store.chunk_bounds(4) == (20, 24)
    assert largest_first(store, [4, 0, 2, 3]) == [0, 2, 3, 4]
    assert largest_first(store, [3, 1]) == [3, 1]


def test_workers_get_the_environment_of_the_cluster_start(monkeypatch):
    """Workers fork from a forkserver that may be older than a variable set since (a
    model trusted, credentials): each cluster still hands them this process's environment."""
    from flows.generate import ClusterStartup

    config = GenerateConfig(**SMALL, workers=1)
    for mark in ("first", "second"):  # the second cluster forks from the same forkserver
        monkeypatch.setenv("MPC_FACTORY_TEST_MARK", mark)
        startup = ClusterStartup(config, config.campaign.to_json())
        try:
            seen = startup.client.run(lambda: os.environ.get("MPC_FACTORY_TEST_MARK"))
        finally:
            startup.close()
        assert list(seen.values()) == [mark]


def _benchmark_smoke(script: str, prefect_server: str) -> list[str]:
    env = {**os.environ, "PREFECT_API_URL": prefect_server}
    result = subprocess.run(
        [sys.executable, script, "--smoke"],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert result.returncode == 0, (result.stdout + result.stderr)[-4000:]
    return result.stdout.strip().splitlines()


def test_chunk_overhead_benchmark_smoke(prefect_server):
    lines = _benchmark_smoke("benchmarks/chunk_overhead.py", prefect_server)
    assert lines[-1].startswith("ratio ") and "per chunk per worker" in lines[-1], lines[-5:]


def test_orchestration_benchmark_smoke(prefect_server):
    """``benchmarks/orchestration.py --smoke`` runs the flow and the former per-chunk-task
    dispatch on a handful of scenarios and prints its ratio line last."""
    lines = _benchmark_smoke("benchmarks/orchestration.py", prefect_server)
    assert lines[-1].startswith("ratio wall / (sum solve_time / workers)"), lines[-5:]
    assert "baseline" in lines[-1]
    assert sum(line.startswith(("candidate", "baseline")) for line in lines) == 2


# -- (b) a real dask scheduler and two dask worker processes -------------------------


def test_flow_on_an_existing_scheduler(reference_run, dask_cluster, tmp_path):
    from distributed import Client

    url, _, _ = reference_run
    store = tmp_path / "remote.zarr"
    state = generate(
        GenerateConfig(**SMALL, store=str(store), chunk_size=3, dask_address=dask_cluster),
        return_state=True,
    )
    assert state.is_completed(), state.message
    summary = state.result()
    assert summary["cluster"] == dask_cluster
    assert summary["chunks_solved"] == list(range(8))
    assert_identical(comparable(store), comparable(url))
    # the chunks ran on the scheduler's workers, both of them
    with Client(dask_cluster, timeout=30) as client:
        done = client.run(lambda dask_worker: len(dask_worker.state.log) > 0)
    assert len(done) == 2 and all(done.values())
    assert _task_run_names(state.state_details.flow_run_id, expected=1) == ["solve-8-chunks"]


# -- (c) resume ----------------------------------------------------------------------


def _solve_times(url) -> np.ndarray:
    return np.asarray(zarr.open_group(str(url), mode="r")["solve_time"][:])


def test_resume_solves_only_what_is_pending(reference_run, tmp_path):
    """Chunk 1 solved before the run; chunk 2 interrupted between its data write and its
    status write (the commit mark): the flow solves chunks 0 and 2 only."""
    url, _, _ = reference_run
    path = str(tmp_path / "resume.zarr")
    config = GenerateConfig(**SMALL, store=path, chunk_size=8, workers=2)
    store = TrajectoryStore.create(path, config.campaign, chunk_size=8)
    solve_chunk(path, 1)
    results = solve_scenarios(store.spec, np.arange(16, 24))
    horizon = store.spec.resolved().horizon
    u_full = np.concatenate([results.u, np.full((8, 1, results.u.shape[2]), np.nan)], axis=1)
    xr.Dataset(  # a crash after the data, before the status: chunk 2 still reads pending
        {
            "x": (("scenario", "time", "state"), results.x),
            "u": (("scenario", "time", "input"), u_full),
            "cost": ("scenario", results.cost),
        }
    ).to_zarr(path, region={"scenario": slice(16, 24)}, zarr_format=3)
    assert u_full.shape[1] == horizon + 1
    assert store.pending_chunks() == [0, 2]
    before = _solve_times(path)

    state = generate(config, return_state=True)
    assert state.is_completed(), state.message
    summary = state.result()
    assert summary["chunks_pending"] == [0, 2] == summary["chunks_solved"]
    assert summary["scenarios_solved"] == 16
    after = _solve_times(path)
    np.testing.assert_array_equal(after[8:16], before[8:16])  # chunk 1 was not re-solved
    assert np.isfinite(after).all()
    assert _task_run_names(state.state_details.flow_run_id, expected=1) == ["solve-2-chunks"]
    assert_identical(comparable(path), comparable(url))

    again = generate(config)  # nothing left: no task, no cluster
    assert again["chunks_pending"] == [] == again["chunks_solved"]
    assert again["counts"] == summary["counts"]
    np.testing.assert_array_equal(_solve_times(path), after)


def test_a_failing_chunk_fails_the_run_and_a_rerun_resumes_it(reference_run, tmp_path):
    """Chunk 1 cannot be written (a file blocks its directory): it is retried, then the
    run fails naming it, the others are written, and a re-run solves chunk 1 only."""
    url, _, _ = reference_run
    path = tmp_path / "failing.zarr"
    config = GenerateConfig(**SMALL, store=str(path), chunk_size=8, workers=2)
    TrajectoryStore.create(str(path), config.campaign, chunk_size=8)
    blocker = path / "x" / "c" / "1"
    blocker.parent.mkdir(parents=True, exist_ok=True)
    blocker.write_text("not a directory")

    state = generate(config, return_state=True)
    assert state.is_failed()
    with pytest.raises(RuntimeError, match=r"chunks \[1\] .* failed after retries"):
        state.result()
    assert TrajectoryStore(str(path)).pending_chunks() == [1]
    artifacts = {artifact.key: artifact for artifact in _artifacts(state.state_details.flow_run_id)}
    assert "| pending | 8 |" in artifacts[SUMMARY_KEY].data
    assert float(artifacts[PROGRESS_KEY].data) == pytest.approx(100.0)

    blocker.unlink()
    summary = generate(config)
    assert summary["chunks_pending"] == [1] == summary["chunks_solved"]
    assert_identical(comparable(path), comparable(url))


def test_mismatched_resume_is_refused(reference_run, tmp_path):
    from storage.store import StoreConfigMismatch

    url, _, _ = reference_run
    fields = {**SMALL, "seed": SMALL["seed"] + 1}
    with pytest.raises(StoreConfigMismatch, match="seed"):
        generate(GenerateConfig(**fields, store=url, chunk_size=8, workers=1))


def test_killed_cli_run_resumes_to_the_same_store(reference_run, prefect_server, tmp_path):
    """A real interruption: ``mpc-factory generate`` (reporting to the test server) is
    SIGKILLed with its Dask workers mid-campaign; the store opens and a re-run solves
    exactly the chunks left pending.  The CLI's worker hangs after three chunks
    (:mod:`tests.flows.hang_after_three_chunks`), so the run is mid-campaign when it is
    killed on any machine, however fast its solves."""
    url, _, _ = reference_run
    path = tmp_path / "killed.zarr"
    config_file = tmp_path / "campaign.json"
    config_file.write_text('{"model": "van_der_pol", "horizon": 20}')
    command = [
        str(BIN / "mpc-factory"),
        "generate",
        "--store",
        str(path),
        "--n-scenarios",
        "24",
        "--seed",
        str(SMALL["seed"]),
        "--chunk-size",
        "1",
        "--workers",
        "1",
        "--config",
        str(config_file),
    ]
    preload = Path(__file__).with_name("hang_after_three_chunks.py")
    env = {**os.environ, "PREFECT_API_URL": prefect_server, "DASK_DISTRIBUTED__WORKER__PRELOAD": f'["{preload}"]'}
    log = open(tmp_path / "cli.log", "w")
    process = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        solved = 0
        while solved < CHUNKS_BEFORE_HANG and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.1)
            try:
                solved = int(np.sum(TrajectoryStore(str(path)).status() != schema.PENDING))
            except (ValueError, FileNotFoundError, KeyError):
                solved = 0  # not there yet, or the template is being written
    finally:
        os.killpg(process.pid, signal.SIGKILL)  # the CLI and its LocalCluster's processes
        process.wait()
        log.close()
    assert solved == CHUNKS_BEFORE_HANG, (tmp_path / "cli.log").read_text()[-3000:]
    store = TrajectoryStore(str(path))
    pending = store.pending_chunks()
    assert len(pending) == 24 - CHUNKS_BEFORE_HANG
    before = _solve_times(path)
    done = np.flatnonzero(store.status() != schema.PENDING)

    summary = generate(GenerateConfig(**SMALL, store=str(path), chunk_size=1, workers=2))
    assert summary["chunks_solved"] == pending  # only the rest was solved
    np.testing.assert_array_equal(_solve_times(path)[done], before[done])
    assert_identical(comparable(path), comparable(url))


# -- (d) the CLI -----------------------------------------------------------------------


def test_cli_help_lists_every_flag_with_its_default():
    from flows.cli import app

    result = CliRunner().invoke(app, ["generate", "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    text = result.output
    for flag in (
        "--store",
        "--n-scenarios",
        "--seed",
        "--model",
        "--nominal-w",
        "--chunk-size",
        "--workers",
        "--dask-address",
        "--config",
        "--horizon",
    ):
        assert flag in text, flag
    for default in (
        "[default: (parallel_reactor)]",
        "[default: (8)]",
        "[default: (--sampled-w)]",
        "[default: (one per CPU core)]",
        "Required unless the --config file sets it",
        "PREFECT_API_URL",
    ):
        assert default in text, default


def test_cli_rejects_bad_values_naming_the_field(tmp_path):
    from flows.cli import app

    runner = CliRunner()
    result = runner.invoke(
        app, ["generate", "--store", str(tmp_path / "s.zarr"), "--n-scenarios", "4", "--seed", "0", "--chunk-size", "0"]
    )
    assert result.exit_code == 2 and "chunk_size" in result.output
    result = runner.invoke(app, ["generate", "--store", str(tmp_path / "s.zarr")])
    assert result.exit_code == 2 and "--n-scenarios" in result.output
    assert not (tmp_path / "s.zarr").exists()


def test_cli_generate_on_the_embedded_server(reference_run, migrated_prefect_home, tmp_path):
    """No PREFECT_API_URL: the CLI runs on Prefect's temporary local server and its
    default LocalCluster; same store as the flow run."""
    url, _, _ = reference_run
    shutil.copytree(migrated_prefect_home, tmp_path / "prefect-home")
    path = tmp_path / "cli.zarr"
    config_file = tmp_path / "campaign.yaml"
    config_file.write_text("model: van_der_pol\nhorizon: 20\nchunk_size: 6\n")
    env = {key: value for key, value in os.environ.items() if key != "PREFECT_API_URL"}
    env.update(PREFECT_HOME=str(tmp_path / "prefect-home"), COLUMNS="200", PREFECT_SERVER_ANALYTICS_ENABLED="false")
    result = subprocess.run(
        [
            str(BIN / "mpc-factory"),
            "generate",
            "--store",
            str(path),
            "--n-scenarios",
            "24",
            "--seed",
            str(SMALL["seed"]),
            "--workers",
            "2",
            "--config",
            str(config_file),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-4000:]
    assert "temporary local server" in output and "4/4" in output
    # the Dask workers reported to the CLI's server instead of starting their own
    assert output.count("Starting temporary server") == 1, output[-4000:]
    assert "solved" in output and "xarray.open_zarr" in output
    assert TrajectoryStore(str(path)).chunk_size == 6
    assert_identical(comparable(path), comparable(url))
