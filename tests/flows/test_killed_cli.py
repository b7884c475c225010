"""A SIGKILLed `mpc-factory generate` leaves nothing running: its temporary Prefect server
(in its own session, out of the CLI's process group) goes with it, and the same command
then resumes the campaign."""

import os
import re
import signal
import subprocess
import time

import numpy as np
import zarr

from flows.prefect_server import PROGRAMS as BIN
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


def test_sigkilled_generate_leaves_no_server_behind_and_resumes(tmp_path):
    store, home, log_path = tmp_path / "k.zarr", tmp_path / "prefect-home", tmp_path / "cli.log"
    env = temporary_server_environment(home)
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
