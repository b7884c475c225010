"""One temporary Prefect server per test session, shared by every flow test."""

import os
import signal
import subprocess
import time

import pytest
import xarray as xr

from flows.prefect_server import PROGRAMS as BIN
from flows.prefect_server import TemporaryServer, drain_prefect_senders, free_port, stop_process_group
from tests.storage.conftest import without_chunking

#: A campaign that solves in milliseconds per scenario: 24 scenarios, 3 chunks of 8.
SMALL = dict(model="van_der_pol", n_scenarios=24, seed=7, horizon=20)

#: The nightly schedule `served` registers.
NIGHTLY_CRON, TIMEZONE = "30 1 * * *", "Europe/Paris"


@pytest.fixture(scope="session")
def prefect_server(tmp_path_factory):
    """The session's one Prefect server: a real ``prefect server start`` process on
    loopback with its own PREFECT_HOME (SQLite); yields its API URL, which this
    process's flows report to."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    home = tmp_path_factory.mktemp("prefect-home")
    server = TemporaryServer(home, services=True, ui=True, log_path=home / "server.log", stop_timeout=20)
    with server, temporary_settings(updates={PREFECT_API_URL: server.api_url}):
        yield server.api_url
        # A flow run from another thread must carry this context (contextvars.copy_context), or
        # it starts an ephemeral server of its own (a "Stopping temporary server" line at exit).
        drain_prefect_senders()


@pytest.fixture(scope="session")
def migrated_prefect_home(tmp_path_factory):
    """A PREFECT_HOME whose database one ``prefect server start`` created and migrated, with
    no runs: a command's temporary server started on a copy of it answers in a warm start's
    time (6 s at load 2 here) instead of a fresh home's (19 s), for the tests whose subject
    is not the first start (tests/flows/test_first_run.py keeps fresh homes)."""
    home = tmp_path_factory.mktemp("migrated-prefect-home")
    with TemporaryServer(home, env={"PREFECT_SERVER_ANALYTICS_ENABLED": "false"}):
        pass
    return home


@pytest.fixture
def dask_cluster(tmp_path):
    """``dask scheduler`` + two ``dask worker --nthreads 1`` on 127.0.0.1, as processes."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
    logs = [open(tmp_path / name, "w") for name in ("scheduler.log", "w1.log", "w2.log")]
    commands = [
        [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
        *[
            [
                str(BIN / "dask"),
                "worker",
                address,
                "--nthreads",
                "1",
                "--nworkers",
                "1",
                "--host",
                "127.0.0.1",
                "--no-dashboard",
                "--name",
                f"w{i}",
            ]
            for i in (1, 2)
        ],
    ]
    processes = []
    try:
        for command, log in zip(commands, logs, strict=True):
            processes.append(
                subprocess.Popen(
                    command, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=tmp_path, start_new_session=True
                )
            )
        from distributed import Client

        with Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=60)
            assert len(client.scheduler_info(n_workers=-1)["workers"]) == 2
        yield address
    finally:
        for process in reversed(processes):  # each with its nanny's worker process
            os.killpg(process.pid, signal.SIGKILL)
        for process in processes:
            process.wait()
        for log in logs:
            log.close()


def comparable(url) -> xr.Dataset:
    """A store's dataset without what legitimately differs between executions:
    wall times (``solve_time``) and what the chunking decides (its attributes and the
    per-work-unit arrays)."""
    return without_chunking(xr.open_zarr(str(url), zarr_format=3).drop_vars("solve_time").load())


@pytest.fixture(scope="session")
def reference_run(prefect_server, tmp_path_factory):
    """The uninterrupted reference: SMALL on a 2-worker LocalCluster, chunks of 8.

    Returns ``(store_url, flow_run_id, summary)``.
    """
    from flows.config import GenerateConfig
    from flows.generate import generate

    url = str(tmp_path_factory.mktemp("reference") / "ref.zarr")
    config = GenerateConfig(**SMALL, store=url, chunk_size=8, workers=2)
    state = generate(config, return_state=True)
    assert state.is_completed(), state.message
    return url, state.state_details.flow_run_id, state.result()


def _client():
    from prefect.client.orchestration import get_client

    return get_client(sync_client=True)


def _wait_for_deployments(names, timeout=120.0):
    deadline = time.monotonic() + timeout
    while True:
        try:
            with _client() as client:
                return {name: client.read_deployment_by_name(name) for name in names}
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(1.0)


#: The session's long-lived ``mpc-factory serve`` processes (the `served` fixture's).
_SERVING: list[subprocess.Popen] = []


@pytest.fixture
def no_other_serve():
    """Pauses the session's other ``serve`` processes for one test: every serve polls the
    one server for the same deployments (same names, same ids), and whichever polls first
    executes a run, so a test about *its* serve's run must be the only one polling."""
    paused = [process for process in _SERVING if process.poll() is None]
    for process in paused:
        os.killpg(process.pid, signal.SIGSTOP)
    try:
        yield
    finally:
        for process in paused:
            os.killpg(process.pid, signal.SIGCONT)


@pytest.fixture(scope="session")
def served(prefect_server, tmp_path_factory):
    """`mpc-factory serve` in the background (one per session), reporting to the session's
    server; yields ``(store_root, {name: deployment}, process)``."""
    root = tmp_path_factory.mktemp("served-stores")
    log_path = root / "serve.log"
    env = {**os.environ, "PREFECT_API_URL": prefect_server, "MPC_FACTORY_STORE_ROOT": str(root)}
    env.pop("MPC_FACTORY_DASK_ADDRESS", None)
    with open(log_path, "wb") as log:
        process = subprocess.Popen(
            [
                str(BIN / "mpc-factory"),
                "serve",
                "--nightly-cron",
                NIGHTLY_CRON,
                "--timezone",
                TIMEZONE,
                "--workers",
                "2",
            ],
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            deployments = _wait_for_deployments(
                [
                    "generate/generate",
                    "generate-nightly/generate-nightly",
                    "sweep/sweep",
                    "reproduce/reproduce",
                    "aggregate/aggregate",
                ]
            )
            _SERVING.append(process)
            yield root, deployments, process
        finally:
            if process in _SERVING:
                _SERVING.remove(process)
            stop_process_group(process, signal.SIGINT, timeout=30)
    assert process.returncode is not None


@pytest.fixture
def isolated_plants(monkeypatch):
    """Nothing trusted or imported beforehand, and whatever a test registers, imports or
    trusts undone after it (the built-in plants loaded first, so the copy holds them)."""
    isolate_plants(monkeypatch)


def isolate_plants(monkeypatch: pytest.MonkeyPatch) -> None:
    """`isolated_plants` for any scope: undone when ``monkeypatch`` is (a module-scoped
    fixture passes its ``pytest.MonkeyPatch.context()``)."""
    import plants.model
    from plants.model import MODEL_PATHS_ENV, TRUSTED_MODELS_ENV

    monkeypatch.setenv(TRUSTED_MODELS_ENV, "")
    monkeypatch.setenv(MODEL_PATHS_ENV, "")
    plants.model.available_models()
    monkeypatch.setattr(plants.model, "_REGISTRY", dict(plants.model._REGISTRY))
    monkeypatch.setattr(plants.model, "_IMPORTED", {})
    monkeypatch.setattr(plants.model, "_SOURCES", {})
    monkeypatch.setattr(plants.model, "_TRUSTED", set())
