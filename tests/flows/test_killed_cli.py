"""A SIGKILLed `mpc-factory generate` leaves nothing running: its temporary Prefect server
(in its own session, out of the CLI's process group) goes with it, and the same command
then resumes the campaign, marks the killed run Crashed (it could not say so itself) and
links the resumed run to it."""

import os
import re
import signal
import subprocess
import time

import numpy as np
import zarr

from flows.prefect_server import PROGRAMS as BIN
from flows.prefect_server import TemporaryServer
from flows.runs import PID, RESUMES
from tests.processes import servers_on, temporary_server_environment, written


def _command(store):
    return [
        str(BIN / "mpc-factory"),
        "generate",
        "--store",
        str(store),
        "--model",
        "van_der_pol",
        "--n-scenarios",
        "200",
        "--seed",
        "1",
        "--horizon",
        "60",
        "--chunk-size",
        "2",
        "--workers",
        "2",
    ]


def test_sigkilled_generate_leaves_no_server_behind_and_resumes(tmp_path, migrated_prefect_home):
    store, home, log_path = tmp_path / "k.zarr", tmp_path / "prefect-home", tmp_path / "cli.log"
    env = temporary_server_environment(home, migrated_prefect_home)
    with open(log_path, "w") as log:
        process = subprocess.Popen(
            _command(store), env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
    try:
        deadline = time.monotonic() + 240
        while written(store) < 4:
            assert process.poll() is None, log_path.read_text()[-3000:]
            assert time.monotonic() < deadline, log_path.read_text()[-3000:]
            time.sleep(0.1)
        port = re.search(r"temporary server on http://127.0.0.1:(\d+)", log_path.read_text()).group(1)
        assert servers_on(port), "the temporary server is not running: the probe below would prove nothing"
        os.kill(process.pid, signal.SIGKILL)  # the CLI alone: no handler of it runs
        process.wait()
        deadline = time.monotonic() + 20
        while servers_on(port) and time.monotonic() < deadline:
            time.sleep(0.25)
        left = servers_on(port)
    finally:
        try:
            os.killpg(process.pid, signal.SIGKILL)  # its LocalCluster's processes, if any stayed
        except ProcessLookupError:
            pass
    for pid in left:  # clean up before failing
        os.kill(pid, signal.SIGKILL)
    assert not left, f"the temporary Prefect server outlived the killed CLI: pids {left}"
    assert 0 < int(np.sum(zarr.open_group(str(store), mode="r")["status"][:] == 0)) < 200

    resumed = subprocess.run(_command(store), env=env, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    assert int(np.sum(zarr.open_group(str(store), mode="r")["status"][:] == 0)) == 0
    assert f"was left Running by pid {process.pid}, which is gone: marked Crashed" in " ".join(resumed.stdout.split())

    killed, resuming = _generate_runs(home)
    assert killed.state.type.value == "CRASHED", killed.state
    assert f"pid {process.pid} on" in killed.state.message and "is gone" in killed.state.message
    assert killed.labels[PID] == str(process.pid)
    assert resuming.state.type.value == "COMPLETED"
    assert resuming.labels[RESUMES] == str(killed.id)


def _generate_runs(home):
    """The generate runs recorded under ``home``, oldest first (read through a server on it)."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowFilter, FlowFilterName
    from prefect.client.schemas.sorting import FlowRunSort
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with TemporaryServer(home) as server, temporary_settings(updates={PREFECT_API_URL: server.api_url}):
        with get_client(sync_client=True) as client:
            runs = client.read_flow_runs(
                flow_filter=FlowFilter(name=FlowFilterName(any_=["generate"])), sort=FlowRunSort.START_TIME_ASC
            )
    assert len(runs) == 2, [(run.name, run.state) for run in runs]
    return runs
