"""`mpc-factory serve` stopped by SIGTERM (``kill``, ``docker stop``) while a generate run
is solving: it stops within seconds, the run is stopped too (its unfinished chunks stay
pending, the run is not Running), and nothing it started is left running."""

import os
import signal
import subprocess
import time

import numpy as np

from flows.prefect_server import PROGRAMS as BIN
from tests.flows.conftest import _wait_for_deployments
from tests.processes import alive, descendants, store_status

STOP_WITHIN_S = 30.0  # measured 4.6 s on a loaded 2-core machine


def _pending(store) -> int:
    status = store_status(store)
    return -1 if status is None else int(np.sum(status == 0))


def test_sigterm_stops_serve_and_its_run_within_seconds(prefect_server, no_other_serve, tmp_path):
    from prefect.client.orchestration import get_client
    from prefect.deployments import run_deployment

    env = {**os.environ, "PREFECT_API_URL": prefect_server, "MPC_FACTORY_STORE_ROOT": str(tmp_path)}
    env.pop("MPC_FACTORY_DASK_ADDRESS", None)
    log_path = tmp_path / "serve.log"
    with open(log_path, "wb") as log:
        process = subprocess.Popen(
            [str(BIN / "mpc-factory"), "serve", "--workers", "2"],
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        deployment = _wait_for_deployments(["generate/generate"])["generate/generate"]
        store = tmp_path / "served.zarr"
        config = dict(deployment.parameters["config"])
        config.update(
            model="van_der_pol", n_scenarios=400, seed=1, horizon=60, chunk_size=2, store=str(store), workers=2
        )
        flow_run = run_deployment(deployment.id, parameters={"config": config}, timeout=0)
        deadline = time.monotonic() + 240
        while not 0 <= _pending(store) <= 396:
            assert process.poll() is None, log_path.read_text()[-3000:]
            assert time.monotonic() < deadline, log_path.read_text()[-3000:]
            time.sleep(0.1)
        started = descendants(process.pid)  # the flow run's process, its cluster's
        signalled = time.monotonic()
        os.kill(process.pid, signal.SIGTERM)
        process.wait(timeout=STOP_WITHIN_S)
        stop_seconds = time.monotonic() - signalled
        deadline = time.monotonic() + 10
        while alive(started) and time.monotonic() < deadline:
            time.sleep(0.25)
        left = alive(started)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"serve left processes behind: {left}"
    assert stop_seconds < STOP_WITHIN_S
    time.sleep(2.0)  # nothing may write after the stop
    pending = _pending(store)
    assert pending > 0, "the run solved to its end after serve was told to stop"
    # The runner reports the run's end over the API as it stops; give that report time to land.
    deadline = time.monotonic() + 20
    with get_client(sync_client=True) as client:
        state = client.read_flow_run(flow_run.id).state
        while state.type.value not in {"CANCELLED", "CRASHED"} and time.monotonic() < deadline:
            time.sleep(0.5)
            state = client.read_flow_run(flow_run.id).state
    assert state.type.value in {"CANCELLED", "CRASHED"}, state
    print(f"serve stopped in {stop_seconds:.1f} s; run {state.type.value}, {pending} of 400 pending")
