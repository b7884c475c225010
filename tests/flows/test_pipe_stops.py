"""Stops that work through a pipe: `mpc-factory generate ... 2>&1 | tee log` stopped by a
Ctrl-C that reaches `tee` too (SIGINT to the pipeline's process group, so the pipe's
reader dies at the same moment), or by SIGTERM with the reader killed at once: the
command still stops within seconds, exits 130 / 143 and gives its lease back."""

import os
import signal
import subprocess
import time

import pytest

from storage.lease import lease_url
from tests.flows.test_stops import STOP_WITHIN_S, _command
from tests.processes import temporary_server_environment, written


@pytest.mark.parametrize(
    "how, code",
    [("SIGINT to the pipeline's group (Ctrl-C)", 130), ("SIGTERM to generate, its reader SIGKILLed", 143)],
)
def test_a_signal_stops_generate_whose_output_goes_through_a_dying_pipe(how, code, tmp_path, migrated_prefect_home):
    store, home = tmp_path / "c.zarr", tmp_path / "prefect-home"
    env = temporary_server_environment(home, migrated_prefect_home)
    default_sigint = dict(preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    with open(tmp_path / "tee.log", "w") as teed:
        reader = subprocess.Popen(
            ["tee", str(tmp_path / "log")],
            stdin=subprocess.PIPE,
            stdout=teed,
            process_group=0,  # a group of its own in this session, which generate joins **default_sigint
        )
    process = subprocess.Popen(
        _command(store), env=env, stdout=reader.stdin, stderr=reader.stdin, process_group=reader.pid, **default_sigint
    )
    reader.stdin.close()  # only the two ends: generate writes, tee reads
    try:
        deadline = time.monotonic() + 240
        while written(store) < 4:
            assert process.poll() is None, (tmp_path / "log").read_text()[-3000:]
            assert time.monotonic() < deadline, (tmp_path / "log").read_text()[-3000:]
            time.sleep(0.1)
        signalled = time.monotonic()
        if how.startswith("SIGINT"):
            os.killpg(reader.pid, signal.SIGINT)
        else:
            os.kill(reader.pid, signal.SIGKILL)
            os.kill(process.pid, signal.SIGTERM)
        process.wait(timeout=STOP_WITHIN_S)
        stop_seconds = time.monotonic() - signalled
    finally:
        for child in (process, reader):
            if child.poll() is None:
                child.kill()
                child.wait()
    assert reader.wait() != 0, "the pipe's reader was not stopped"
    assert process.returncode == code, (process.returncode, (tmp_path / "log").read_text()[-3000:])
    assert stop_seconds < STOP_WITHIN_S
    assert not os.path.exists(lease_url(str(store))), "the lease was left behind"
    print(f"{how}: stopped in {stop_seconds:.1f} s, exit {process.returncode}")
