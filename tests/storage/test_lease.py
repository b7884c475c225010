"""One writer per store: the lease refuses a second run naming the owner, and is taken
over once its dead owner's lease expires; on local disk and on S3 (moto)."""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import xarray as xr

from flows.prefect_server import PROGRAMS as BIN
from storage.lease import StoreBusy, StoreLease, lease_url
from tests.storage.conftest import tree_digest


def test_a_second_run_is_refused_naming_the_owner_and_gets_it_after_release(tmp_path):
    url = str(tmp_path / "c.zarr")
    with StoreLease(url, ttl=30) as first:
        record = json.loads(open(lease_url(url)).read())
        assert record["owner"] == first.token and record["pid"] == os.getpid()
        assert record["expires"] == pytest.approx(record["heartbeat"] + 30)
        with pytest.raises(StoreBusy, match=rf"store: {url} is in use by .*pid {os.getpid()}.*nothing was written"):
            StoreLease(url, ttl=30).acquire()
    assert not os.path.exists(lease_url(url))
    with StoreLease(url, ttl=30):
        pass
    assert not (tmp_path / "c.zarr").exists(), "a lease never creates the store itself"


def test_the_heartbeat_keeps_a_short_lease_alive(tmp_path):
    url = str(tmp_path / "c.zarr")
    with StoreLease(url, ttl=1.2) as lease:
        first = json.loads(open(lease_url(url)).read())
        # Renewals, not a sleep against the ttl (a starved heartbeat thread would fail that): the
        # lease must come to expire a whole ttl after its first expiry, which only renewals do.
        deadline = time.monotonic() + 60
        while True:
            record = json.loads(open(lease_url(url)).read())
            if record["expires"] > first["expires"] + 1.2 or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        assert record["heartbeat"] > first["heartbeat"] and record["expires"] > first["expires"] + 1.2
        assert record["owner"] == first["owner"] and not lease.lost
        with pytest.raises(StoreBusy):
            StoreLease(url, ttl=1.2).acquire()


def _dead_owner_lease(url, expires_in):
    """A lease left by a process that died (SIGKILL: no release)."""
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    ).stdout.strip()
    now = time.time()
    record = {
        "owner": "dead-owner",
        "user": "someone",
        "host": "elsewhere",
        "pid": int(dead),
        "command": "mpc-factory generate",
        "heartbeat": now,
        "expires": now + expires_in,
    }
    with open(lease_url(url), "w") as handle:
        json.dump(record, handle)
    return record


def test_a_dead_owners_lease_is_taken_over_after_it_expires(tmp_path):
    url = str(tmp_path / "c.zarr")
    _dead_owner_lease(url, expires_in=30)  # another host: only the expiry tells it died
    with pytest.raises(StoreBusy, match="in use by someone@elsewhere"):
        StoreLease(url).acquire()
    _dead_owner_lease(url, expires_in=-1)
    with StoreLease(url, ttl=30) as lease:
        assert json.loads(open(lease_url(url)).read())["owner"] == lease.token
    assert os.listdir(tmp_path) == [], "no temporary or set-aside lease files left"


def test_a_dead_process_of_this_host_is_taken_over_at_once(tmp_path):
    import socket

    url = str(tmp_path / "c.zarr")
    record = _dead_owner_lease(url, expires_in=30)
    record["host"] = socket.gethostname()  # a SIGKILLed run of this machine
    open(lease_url(url), "w").write(json.dumps(record))
    with StoreLease(url, ttl=30) as lease:
        assert json.loads(open(lease_url(url)).read())["owner"] == lease.token
    record["pid"] = os.getpid()  # alive: refused
    open(lease_url(url), "w").write(json.dumps(record))
    with pytest.raises(StoreBusy):
        StoreLease(url, ttl=30).acquire()


def test_a_taken_over_lease_is_not_renewed_by_its_late_owner(tmp_path):
    url = str(tmp_path / "c.zarr")
    late = StoreLease(url, ttl=30).acquire()
    late._stop.set()  # its heartbeat stalls (a suspended process)
    record = json.loads(open(lease_url(url)).read())
    record["expires"] = time.time() - 1
    open(lease_url(url), "w").write(json.dumps(record))
    with StoreLease(url, ttl=30) as taker:
        assert late.renew() is False and late.lost
        assert json.loads(open(lease_url(url)).read())["owner"] == taker.token
        late.release()  # gives back nothing it no longer holds
        assert json.loads(open(lease_url(url)).read())["owner"] == taker.token


@pytest.mark.slow
def test_two_concurrent_cli_runs_one_solves_the_other_writes_nothing(tmp_path, solved_store):
    """Two `mpc-factory solve-local` processes started together on one new store: they ask
    for the lease within a second or two of each other, while the winner solves for
    several seconds (400 scenarios); the loser refuses, naming the winner."""
    url = str(tmp_path / "race.zarr")
    command = [
        str(BIN / "mpc-factory"),
        "solve-local",
        "--store",
        url,
        "--model",
        "van_der_pol",
        "--n-scenarios",
        "400",
        "--seed",
        "4",
        "--horizon",
        "20",
        "--chunk-size",
        "8",
    ]
    env = {**os.environ, "COLUMNS": "300"}
    runs = [
        subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env) for _ in range(2)
    ]
    try:
        results = [(run.pid, *run.communicate(timeout=600), run.returncode) for run in runs]
    finally:
        for run in runs:
            if run.poll() is None:
                run.kill()
    codes = sorted(code for *_, code in results)
    assert codes != [0, 0], "both ran in turn: no contest (the winner finished before the other asked)"
    assert codes == [0, 2], results
    ((winner, *_),) = [r for r in results if r[-1] == 0]
    ((_, loser_out, loser_err, _),) = [r for r in results if r[-1] == 2]
    loser = loser_err.strip()
    assert "is in use by" in loser and f"pid {winner}" in loser and "nothing was written" in loser
    assert "\n" not in loser and loser_out == ""
    # The store is what one run writes: its first 10 scenarios are the session's solved_store
    # (same seed; a scenario is a pure function of (seed, id)), and every scenario is done.
    ours, reference = xr.open_zarr(url).load(), xr.open_zarr(solved_store.url).load()
    assert int((ours["status"] == 0).sum()) == 0
    for name in ("x", "u", "cost", "status", "x0", "w"):
        np.testing.assert_array_equal(ours[name].values[:10], reference[name].values, err_msg=name)
    assert not os.path.exists(lease_url(url))


@pytest.mark.slow
def test_a_cli_run_on_a_store_in_use_is_refused_and_the_store_is_unchanged(tmp_path, solved_store):
    import shutil

    url = str(tmp_path / "busy.zarr")
    shutil.copytree(solved_store.url, url)
    before = tree_digest(url)
    with StoreLease(url, ttl=60):
        result = subprocess.run(
            [
                str(BIN / "mpc-factory"),
                "solve-local",
                "--store",
                url,
                "--model",
                "van_der_pol",
                "--n-scenarios",
                "10",
                "--seed",
                "4",
                "--horizon",
                "20",
                "--chunk-size",
                "4",
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert result.returncode == 2 and "is in use by" in result.stderr, result.stderr
    assert tree_digest(url) == before


def test_the_lease_on_s3(bucket):
    """Exclusive create is a conditional put (If-None-Match) on S3; the same refusals."""
    import s3fs

    url = "s3://campaigns/leased.zarr"
    fs = s3fs.S3FileSystem(**bucket)
    with StoreLease(url, storage_options=bucket, ttl=30) as first:
        assert json.loads(fs.cat_file("campaigns/leased.zarr.lease"))["owner"] == first.token
        with pytest.raises(StoreBusy, match=rf"store: {url} is in use by .*pid {os.getpid()}"):
            StoreLease(url, storage_options=bucket, ttl=30).acquire()
        assert first.renew() and not first.lost
    assert not fs.exists("campaigns/leased.zarr.lease")
    # A dead owner's expired lease is taken over.
    fs.pipe_file(
        "campaigns/leased.zarr.lease",
        json.dumps({"owner": "dead", "host": "gone", "pid": 1, "expires": time.time() - 1}).encode(),
    )
    with StoreLease(url, storage_options=bucket, ttl=30) as taker:
        assert json.loads(fs.cat_file("campaigns/leased.zarr.lease"))["owner"] == taker.token
