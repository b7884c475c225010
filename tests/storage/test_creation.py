"""Creation that can be resumed: a creation cut off by a full disk leaves no store and the
same command then finishes the campaign as a clean run would; racing creators never
damage the store nor meet a raw zarr error; an object-store creation cut off before its
root metadata is finished by the next one."""

import json
import os
import subprocess
import sys
import time
import uuid

import numpy as np
import xarray as xr

from flows.prefect_server import PROGRAMS as BIN
from optimal_control.campaign import CampaignSpec
from storage.store import CREATING_MARKER, TrajectoryStore
from tests.storage.conftest import SMALL


def _solve_local(url):
    return subprocess.run(
        [
            str(BIN / "mpc-factory"),
            "solve-local",
            "--store",
            str(url),
            "--model",
            SMALL["model"],
            "--n-scenarios",
            str(SMALL["n_scenarios"]),
            "--seed",
            str(SMALL["seed"]),
            "--horizon",
            str(SMALL["horizon"]),
            "--chunk-size",
            "4",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "COLUMNS": "300"},
    )


def _bytes_used(path) -> int:
    return sum(os.stat(os.path.join(d, n)).st_blocks * 512 for d, _, names in os.walk(path) for n in names)


def test_a_creation_cut_off_by_a_full_disk_is_finished_by_the_same_command(small_disk, tmp_path, solved_store):
    template = tmp_path / "template.zarr"
    TrajectoryStore.create(str(template), CampaignSpec(**SMALL), chunk_size=4)
    needed = _bytes_used(template)
    free = os.statvfs(small_disk).f_bavail * os.statvfs(small_disk).f_frsize
    ballast = small_disk / "ballast"
    with open(ballast, "wb") as handle:  # leave room for the lease, not for the template
        handle.write(b"\0" * (free - needed // 3))
    url = small_disk / "c.zarr"
    cut = _solve_local(url)
    assert cut.returncode == 1, (cut.returncode, cut.stdout, cut.stderr)
    assert "No space left on device" in cut.stderr, cut.stderr
    assert sorted(os.listdir(small_disk)) == ["ballast"], "a cut-off creation left a store or its debris"
    ballast.unlink()  # the space comes back
    done = _solve_local(url)
    assert done.returncode == 0, done.stderr
    ours, reference = xr.open_zarr(str(url)).load(), xr.open_zarr(solved_store.url).load()
    xr.testing.assert_identical(ours.drop_vars("solve_time"), reference.drop_vars("solve_time"))


RACER = """
import json, sys, time
from optimal_control.campaign import CampaignSpec
from storage.store import TrajectoryStore
base, pairs = sys.argv[1], int(sys.argv[2])
spec = CampaignSpec(**json.loads(sys.argv[3]))
outcomes = []
for i in range(pairs):
    print("ready", flush=True)
    t0 = float(sys.stdin.readline())  # the pair's instant, the same for both racers
    while time.time() < t0:
        time.sleep(0.001)
    try:
        TrajectoryStore.open_or_create(f"{base}/race-{i}.zarr", spec, 4)
        outcomes.append("ok")
    except Exception as error:
        outcomes.append(f"{type(error).__module__}.{type(error).__name__}: {error}")
print(json.dumps(outcomes))
"""

#: From the moment both racers are ready to the pair's start: time for both to wake.
LEAD_S = 0.5


def test_twelve_racing_pairs_of_creators_both_get_the_one_store(tmp_path):
    pairs = 12
    spec = CampaignSpec(**SMALL)
    racers = [
        subprocess.Popen(
            [sys.executable, "-c", RACER, str(tmp_path), str(pairs), json.dumps(SMALL)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONPATH": os.getcwd()},
        )
        for _ in range(2)
    ]
    # Each pair starts at one instant set once both racers are ready (imports done, the
    # previous pair's creation finished): no fixed wait for a loaded machine's imports.
    for _ in range(pairs):
        for racer in racers:
            assert racer.stdout.readline().strip() == "ready", racer.communicate(timeout=60)[1][-3000:]
        t0 = time.time() + LEAD_S
        for racer in racers:
            racer.stdin.write(f"{t0!r}\n")
            racer.stdin.flush()
    results = [json.loads(racer.communicate(timeout=300)[0]) for racer in racers]
    assert all(outcome == "ok" for outcomes in results for outcome in outcomes), results
    reference = tmp_path / "reference.zarr"
    TrajectoryStore.create(str(reference), spec, chunk_size=4)
    expected = xr.open_zarr(str(reference)).load()
    for i in range(pairs):
        store = TrajectoryStore(str(tmp_path / f"race-{i}.zarr"))
        assert store.pending_chunks() == [0, 1, 2]
        xr.testing.assert_identical(store.load(), expected)
    assert sorted(name for name in os.listdir(tmp_path) if "creating" in name) == [], "debris of a creation"


def test_an_object_store_creation_cut_off_before_its_root_metadata_is_finished(bucket):
    import s3fs

    fs = s3fs.S3FileSystem(**bucket)
    spec = CampaignSpec(**{**SMALL, "n_scenarios": 6})
    whole = f"campaigns/whole-{uuid.uuid4().hex[:6]}.zarr"
    TrajectoryStore.create(f"s3://{whole}", spec, chunk_size=3, storage_options=bucket)
    # What a creation cut off after its marker and some arrays leaves: no root zarr.json.
    cut = f"campaigns/cut-{uuid.uuid4().hex[:6]}.zarr"
    fs.pipe_file(f"{cut}/{CREATING_MARKER}", b"")
    for key in sorted(fs.find(whole))[:5]:
        if not key.endswith(f"{whole}/zarr.json"):
            fs.pipe_file(cut + key[len(whole) :], fs.cat_file(key))
    fs.invalidate_cache()
    assert not TrajectoryStore.exists(f"s3://{cut}", bucket), "a prefix without root metadata is not a store yet"
    store = TrajectoryStore.open_or_create(f"s3://{cut}", spec, 3, storage_options=bucket)
    fs.invalidate_cache()
    assert not fs.exists(f"{cut}/{CREATING_MARKER}")
    expected = xr.open_zarr(f"s3://{whole}", storage_options=bucket).load()
    xr.testing.assert_identical(store.load(), expected)
    np.testing.assert_array_equal(store.status(), 0)
