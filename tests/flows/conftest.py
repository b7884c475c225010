"""One temporary Prefect server per test session, shared by every flow test."""

import os
import socket

import pytest
import xarray as xr

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "warning")

#: A campaign that solves in milliseconds per scenario: 24 scenarios, 3 chunks of 8.
SMALL = dict(model="van_der_pol", n_scenarios=24, seed=7, horizon=20)


@pytest.fixture(scope="session")
def prefect_server():
    """A temporary Prefect server (its own SQLite database); yields its API URL."""
    from prefect.settings import PREFECT_API_URL
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=60):
        yield PREFECT_API_URL.value()


def comparable(url) -> xr.Dataset:
    """A store's dataset without what legitimately differs between executions:
    wall times (``solve_time``) and the chunking attribute."""
    ds = xr.open_zarr(str(url), zarr_format=3).drop_vars("solve_time").load()
    ds.attrs.pop("chunk_size")
    return ds


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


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
