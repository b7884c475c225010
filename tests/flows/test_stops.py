"""Clean stops: a real `mpc-factory generate` process, stopped by a real signal, exits
within seconds, records its Prefect run as Crashed (not Running), leaves no process
behind, says how to resume, and the same command then finishes the campaign."""

import json
import os
import signal
import sqlite3
import subprocess
import time

import numpy as np
import pytest
import zarr

from flows.prefect_server import PROGRAMS as BIN
from tests.processes import temporary_server_environment, written

STOP_WITHIN_S = 30.0  # measured 2 s on a loaded 2-core machine; generous for CI
N_SCENARIOS = 300


def _command(store):
    # Long enough that a signal sent once 4 scenarios are written lands mid-run even on a loaded
    # machine: ~11 s of solving (26 scenarios/s on 2 workers at load 3 here), where the stop took
    # 2.4 s and wrote 4 more scenarios. (600 scenarios, from e742515, answered a failure whose real
    # cause was an inherited, ignored SIGINT (3c0f98a); the resume solved all of them again.)
    return [
        str(BIN / "mpc-factory"),
        "generate",
        "--store",
        str(store),
        "--model",
        "van_der_pol",
        "--n-scenarios",
        str(N_SCENARIOS),
        "--seed",
        "1",
        "--horizon",
        "120",
        "--chunk-size",
        "2",
        "--workers",
        "2",
    ]


def _flow_run_states(home) -> list[str]:
    with sqlite3.connect(home / "prefect.db") as db:
        return [row[0] for row in db.execute("select state_type from flow_run")]


@pytest.mark.parametrize("how", ["SIGINT to the process group (Ctrl-C)", "SIGTERM to the process"])
def test_a_signal_stops_generate_within_seconds_and_the_run_resumes(how, tmp_path, migrated_prefect_home):
    store, home = tmp_path / "c.zarr", tmp_path / "prefect-home"
    env = temporary_server_environment(home, migrated_prefect_home)
    log_path = tmp_path / "cli.log"
    with open(log_path, "w") as log:
        # As from a terminal: SIGINT at its default. A child inherits an ignored SIGINT
        # (whatever in this test session ignored it), and Python then leaves it ignored.
        process = subprocess.Popen(
            _command(store),
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
    try:
        deadline = time.monotonic() + 240
        while written(store) < 4:
            assert process.poll() is None, log_path.read_text()[-3000:]
            assert time.monotonic() < deadline, log_path.read_text()[-3000:]
            time.sleep(0.1)
        signalled = time.monotonic()
        if how.startswith("SIGINT"):
            os.killpg(process.pid, signal.SIGINT)
        else:
            os.kill(process.pid, signal.SIGTERM)
        process.wait(timeout=STOP_WITHIN_S)
        stop_seconds = time.monotonic() - signalled
        # Nothing of the run is left: its LocalCluster's processes went with it, and the
        # temporary server (in its own session) was stopped.
        for _ in range(40):
            try:
                os.killpg(process.pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.25)
        else:
            pytest.fail("processes of the stopped run are still alive")
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    output = log_path.read_text()
    # What a shell reports for a process stopped by the signal: 128 + 2 (SIGINT), 128 + 15 (SIGTERM).
    assert process.returncode == (130 if how.startswith("SIGINT") else 143), output[-3000:]
    assert stop_seconds < STOP_WITHIN_S
    assert "generate interrupted" in output and "run the same command to resume" in output
    assert "Traceback" not in output.split("generate interrupted")[-1]
    assert _flow_run_states(home) == ["CRASHED"]
    pending_after_stop = int(np.sum(zarr.open_group(str(store), mode="r")["status"][:] == 0))
    assert 0 < pending_after_stop < N_SCENARIOS

    resumed = subprocess.run(_command(store), env=env, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    assert int(np.sum(zarr.open_group(str(store), mode="r")["status"][:] == 0)) == 0
    assert sorted(_flow_run_states(home)) == ["COMPLETED", "CRASHED"]
    print(json.dumps({"how": how, "stop_seconds": round(stop_seconds, 1), "pending_after_stop": pending_after_stop}))
