"""A writer that lost its lease writes nothing more: the probe's SIGSTOP / take-over /
SIGCONT sequence on a real `mpc-factory solve-local` process, on disk and on S3 (moto).

The run is frozen past its lease's expiry; another owner (this test, through a real
lease) takes the lease over; the run is woken.  It must stop before its next write, in
one line naming the new owner, exit non-zero, and leave the store exactly as it was at
the take-over; the same command run afterwards finishes the campaign with the data of a
clean run."""

import hashlib
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
import zarr

from flows.prefect_server import PROGRAMS as BIN
from storage.lease import LeaseLost, StoreLease, lease_url
from tests.storage.conftest import CREDENTIALS

S3_SCENARIOS = 60
TTL = "5"  # seconds: short, so the frozen run's lease expires quickly; long enough for a loaded machine


def _command(url, n_scenarios: int = 400):
    """A campaign long enough to be frozen mid-run: 400 scenarios on disk; on S3, where each
    chunk's write is a few dozen requests to moto, 60 are (the finishing run then writes 30
    chunks rather than 200, and the test takes a minute rather than three)."""
    return [
        str(BIN / "mpc-factory"),
        "solve-local",
        "--store",
        url,
        "--model",
        "van_der_pol",
        "--n-scenarios",
        str(n_scenarios),
        "--seed",
        "4",
        "--horizon",
        "20",
        "--chunk-size",
        "2",
    ]


def _written(url, storage_options):
    try:
        status = np.asarray(zarr.open_group(url, mode="r", storage_options=storage_options)["status"][:])
    except Exception:  # not created yet
        return 0
    return int(np.sum(status != 0))


def local_files(url):
    """Every file of a local store, hashed, by its path in the store."""
    return {
        str(file.relative_to(url)): hashlib.sha256(file.read_bytes()).hexdigest()
        for file in sorted(Path(url).rglob("*"))
        if file.is_file()
    }


def _late_writes(before: dict, after: dict) -> set[str]:
    """What the woken run may still have changed: the files of the one chunk whose write
    was in flight when it froze between a fence check and the write it guards (a region
    write goes file by file, and a process frozen inside it finishes it when woken): that
    chunk's data, or its status mark after its data.  Never metadata, never a second chunk."""
    changed = {key for key in set(before) | set(after) if before.get(key) != after.get(key)}
    # Chunk keys: "x/c/<chunk>/0/0", or the work-unit index's "work_unit_counts/c.<chunk>.0".
    within = [key.split("/", 1)[1] for key in changed]
    assert all(name.startswith(("c/", "c.")) for name in within), f"metadata changed: {sorted(changed)}"
    chunks = {name[2:].split("/")[0].split(".")[0] for name in within}
    assert len(chunks) <= 1, f"more than one chunk written after the take-over: {sorted(changed)}"
    return changed


def _freeze_take_over_wake(url, env, storage_options, digest, tmp_path, n_scenarios: int = 400):
    log = open(tmp_path / "frozen.log", "w+")
    run = subprocess.Popen(_command(url, n_scenarios), env=env, stdout=log, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while _written(url, storage_options) < 6:
            assert run.poll() is None, run.stderr.read()
            assert time.monotonic() < deadline, "the run wrote nothing in time"
            time.sleep(0.1)
        os.kill(run.pid, signal.SIGSTOP)
        probe = StoreLease(url, storage_options, ttl=60)
        while (probe.read() or {}).get("expires", 0) > time.time() - 0.5:
            time.sleep(0.2)
        taker = StoreLease(url, storage_options, ttl=60).acquire()  # the frozen owner's pid lives: expiry only
        try:
            assert taker.generation == 2
            at_take_over = digest()
            os.kill(run.pid, signal.SIGCONT)
            woken = time.monotonic()
            _, err = run.communicate(timeout=120)
            stop_seconds = time.monotonic() - woken
            late = _late_writes(at_take_over, digest())
            assert (probe.read() or {}).get("owner") == taker.token, "the woken run touched the new owner's lease"
        finally:
            taker.release()
    finally:
        if run.poll() is None:
            os.kill(run.pid, signal.SIGCONT)
            run.kill()
            run.wait()
        log.close()
    line = err.strip()
    assert run.returncode == 2, (run.returncode, err)
    # The frozen run's Dask workers are not stopped: one whose fence check fell between the
    # lease's expiry and the take-over reports the expiry; otherwise the new holder is named.
    named = f"pid {os.getpid()}" in line or "the lease has expired" in line
    assert "\n" not in line and "lost its lease" in line and named, line
    print(
        f"woken, the run stopped in {stop_seconds:.1f} s (exit {run.returncode}); after the take-over "
        f"it changed {len(late)} files: {sorted(late)}"
    )
    return at_take_over


def _finish_and_compare(url, env, storage_options, solved_store, n_scenarios: int = 400):
    done = subprocess.run(_command(url, n_scenarios), env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    ours = xr.open_zarr(url, storage_options=storage_options).load()
    reference = xr.open_zarr(solved_store.url).load()
    assert int((ours["status"] == 0).sum()) == 0
    for name in ("x", "u", "cost", "status", "x0", "w"):
        np.testing.assert_array_equal(ours[name].values[:10], reference[name].values, err_msg=name)


def test_a_frozen_writer_whose_lease_was_taken_over_stops_before_its_next_write(tmp_path, solved_store):
    url = str(tmp_path / "fenced.zarr")
    env = {**os.environ, "MPC_FACTORY_LEASE_TTL": TTL, "COLUMNS": "300"}
    _freeze_take_over_wake(url, env, None, lambda: local_files(url), tmp_path)
    assert not os.path.exists(lease_url(url))
    _finish_and_compare(url, env, None, solved_store)


def test_the_same_on_s3(tmp_path, bucket, s3_endpoint, solved_store):
    import s3fs

    url = "s3://campaigns/fenced.zarr"
    fs = s3fs.S3FileSystem(**bucket)
    env = {
        **os.environ,
        # Each heartbeat is a read and a put through moto: on a loaded machine a 5 s lease
        # expired before the first chunk once.
        "MPC_FACTORY_LEASE_TTL": "15",
        "COLUMNS": "300",
        "AWS_ENDPOINT_URL": s3_endpoint,
        "AWS_ACCESS_KEY_ID": CREDENTIALS["key"],
        "AWS_SECRET_ACCESS_KEY": CREDENTIALS["secret"],
    }

    def digest():
        fs.invalidate_cache()
        prefix = "campaigns/fenced.zarr/"
        return {key[len(prefix) :]: hashlib.sha256(fs.cat_file(key)).hexdigest() for key in sorted(fs.find(prefix))}

    _freeze_take_over_wake(url, env, bucket, digest, tmp_path, S3_SCENARIOS)
    fs.invalidate_cache()
    assert not fs.exists("campaigns/fenced.zarr.lease")
    _finish_and_compare(url, env, bucket, solved_store, S3_SCENARIOS)


def test_the_fence_refuses_a_lease_that_is_not_ours_and_names_the_new_owner(tmp_path):
    url = str(tmp_path / "c.zarr")
    old = StoreLease(url, ttl=30).acquire()
    fence = old.fence()
    fence.check()  # ours: passes
    old._stop.set()  # its heartbeat stalls
    record = json.loads(open(lease_url(url)).read())
    record["expires"] = time.time() - 1
    open(lease_url(url), "w").write(json.dumps(record))
    with StoreLease(url, ttl=30, command="the new owner") as new:
        with pytest.raises(LeaseLost, match=r"lost its lease .*the new owner"):
            fence.check("writing chunk 3")
        with pytest.raises(LeaseLost, match="before writing chunk 3"):
            old.check("writing chunk 3")
        assert old.lost and json.loads(open(lease_url(url)).read())["owner"] == new.token
    with pytest.raises(LeaseLost, match="the lease is gone"):
        fence.check()
