"""The first run on a fresh machine: the temporary Prefect server's startup deadline is
the one configured (set before Prefect loads its settings), and a server that does not
start in time, or exits, says why (its own last log lines) and what to do."""

import re
import subprocess
import sys

import pytest

from flows.prefect_server import PROGRAMS, ServerDidNotStart, TemporaryServer
from tests.processes import servers_on, temporary_server_environment

TIMEOUT_ENV = "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS"


def _generate(store):
    return [
        str(PROGRAMS / "mpc-factory"),
        "generate",
        "--store",
        str(store),
        "--model",
        "van_der_pol",
        "--n-scenarios",
        "2",
        "--seed",
        "0",
        "--horizon",
        "10",
        "--workers",
        "1",
    ]


def test_a_cold_start_past_its_deadline_says_why_and_what_to_do(tmp_path):
    """A fresh PREFECT_HOME, no bytecode, and a deadline of 2 s: far below the cold start
    benchmarks/server_start.py measures (about 10 s and more on 2 cores)."""
    env = temporary_server_environment(tmp_path / "fresh-home")
    env.update(PYTHONDONTWRITEBYTECODE="1", **{TIMEOUT_ENV: "2"})
    store = tmp_path / "first.zarr"
    run = subprocess.run(_generate(store), env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 1, run.stdout[-2000:] + run.stderr[-2000:]
    line = " ".join(run.stderr.split())
    assert "did not answer http://127.0.0.1:" in line and f"within 2 s ({TIMEOUT_ENV})" in line, line
    assert "its last log lines:" in line, line
    assert f"raise {TIMEOUT_ENV}" in line and "PREFECT_API_URL" in line, line
    assert "Traceback" not in run.stderr
    port = re.search(r"temporary server on http://127.0.0.1:(\d+) \(waiting up to 2 s\)", run.stdout).group(1)
    assert not servers_on(port), "the server that did not answer in time was left running"
    assert not store.exists(), "nothing may be written before the server answers"


@pytest.mark.parametrize(("value", "expected"), [(None, "120.0"), ("77", "77.0")])
def test_the_deadline_setting_reaches_the_wait(value, expected, tmp_path):
    """In a fresh interpreter, as the CLI starts: the default (120 s, not Prefect's 20 s)
    and a user's value are what the server's wait uses."""
    env = temporary_server_environment(tmp_path / "home")
    env.pop(TIMEOUT_ENV, None)
    if value is not None:
        env[TIMEOUT_ENV] = value
    probe = "import flows.cli; from flows.prefect_server import TemporaryServer; print(TemporaryServer().timeout)"
    run = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.split()[-1] == expected


def test_a_deadline_out_of_range_is_refused_in_one_line(tmp_path):
    env = temporary_server_environment(tmp_path / "home")
    env[TIMEOUT_ENV] = "0"
    run = subprocess.run(_generate(tmp_path / "s.zarr"), env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 2, run.stdout[-2000:] + run.stderr[-2000:]
    assert f"{TIMEOUT_ENV}: must be in [1, 3600] seconds, got 0" in " ".join(run.stderr.split())


def test_a_server_that_exits_quotes_its_own_log(tmp_path):
    """PREFECT_HOME is a file: the server cannot open its database and exits; the error
    quotes the server's own words."""
    home = tmp_path / "not-a-directory"
    home.write_text("")
    with pytest.raises(ServerDidNotStart) as error:
        TemporaryServer(home, startup_timeout=300).start()
    message = str(error.value)
    assert "exited with code" in message and "unable to open database file" in message, message
