"""Failures no retry can fix are not retried and name their cause: a disk that fills
mid-run stops `generate` at its first failed chunk with "No space left on device" (before:
every remaining chunk was solved and retried on the full disk, and the last line never
said why); a read-only store is refused naming it."""

import errno
import os
import subprocess
import threading

import numpy as np
import pytest

from flows.prefect_server import PROGRAMS as BIN
from optimal_control.campaign import CampaignSpec
from storage.store import TrajectoryStore
from tasks.prefect_tasks import chunk_failure, hopeless
from tasks.solving import solve_chunk, solve_scenarios
from tests.processes import temporary_server_environment

CAMPAIGN = dict(model="van_der_pol", n_scenarios=40, seed=2, horizon=20)


def _generate(url, env):
    return subprocess.run(
        [
            str(BIN / "mpc-factory"),
            "generate",
            "--store",
            str(url),
            "--model",
            CAMPAIGN["model"],
            "--n-scenarios",
            str(CAMPAIGN["n_scenarios"]),
            "--seed",
            str(CAMPAIGN["seed"]),
            "--horizon",
            str(CAMPAIGN["horizon"]),
            "--chunk-size",
            "2",
            "--workers",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )


def test_a_disk_that_fills_mid_run_stops_generate_at_once_naming_the_cause(small_disk, tmp_path, migrated_prefect_home):
    url = small_disk / "c.zarr"
    TrajectoryStore.create(str(url), CampaignSpec(**CAMPAIGN), chunk_size=2)
    stat = os.statvfs(small_disk)
    with open(small_disk / "ballast", "wb") as handle:  # room for the lease and its renewals only
        handle.write(b"\0" * (stat.f_bavail * stat.f_frsize - 16 * 1024))
    done = _generate(url, temporary_server_environment(tmp_path / "home", migrated_prefect_home))
    output = done.stdout + done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert done.returncode == 1, output[-3000:]
    assert "No space left on device" in last and "free space" in last, last
    assert "retrying" not in output, "a chunk was retried on a full disk"
    assert "not retried" in output
    status = np.asarray(TrajectoryStore(str(url)).status())
    assert np.sum(status != 0) == 0, "nothing fits, nothing is marked done"


def test_a_read_only_store_is_named_as_such_and_not_retried(small_disk, tmp_path):
    url = small_disk / "c.zarr"
    spec = CampaignSpec(**CAMPAIGN)
    TrajectoryStore.create(str(url), spec, chunk_size=2)
    if subprocess.run(["mount", "-o", "remount,ro", str(small_disk)]).returncode != 0:
        pytest.skip("cannot remount the tmpfs read-only")
    store = TrajectoryStore(str(url))
    with pytest.raises(OSError) as raised:
        store.write_chunk(0, solve_scenarios(store.spec, np.arange(2)))
    assert raised.value.errno == errno.EROFS
    assert "read-only" in hopeless(raised.value)
    with pytest.raises(OSError):
        solve_chunk(str(url), 1)
    done = _generate(url, temporary_server_environment(tmp_path / "home"))
    assert done.returncode == 1 and "Read-only file system" in done.stderr, done.stderr
    assert "temporary server" not in done.stdout, "refused before Prefect starts"


#: What the cancelled task below waits for: set once it is cancelled, so its thread ends at
#: once (a ``time.sleep(30)`` held the cluster's close for its 30 s).
RELEASE = threading.Event()


def _wait_for_release() -> None:
    RELEASE.wait(30)


def test_a_chunk_task_that_ends_without_an_error_is_a_failure_a_retry_may_fix():
    """A future the scheduler cancelled (its worker was killed) has no exception: the
    dispatch retries it instead of failing the run on ``None``."""
    from distributed import Client, LocalCluster

    RELEASE.clear()
    with (
        LocalCluster(n_workers=1, processes=False, threads_per_worker=1, dashboard_address=None) as cluster,
        Client(cluster) as client,
    ):
        future = client.submit(_wait_for_release, pure=False)  # in this process: the same RELEASE
        try:
            future.cancel()
            assert future.exception() is None  # what the dispatch is given
            error = chunk_failure(future)
        finally:
            RELEASE.set()
    assert "cancelled" in str(error)
    assert hopeless(error) is None


def test_errors_a_retry_may_fix_are_retried():
    assert hopeless(ConnectionResetError(errno.ECONNRESET, "reset")) is None
    assert hopeless(RuntimeError("a solver crashed")) is None
    assert "no space" in hopeless(OSError(errno.ENOSPC, "No space left on device", "/x"))
