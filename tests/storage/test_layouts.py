"""Store layouts: a schema-3 store (layout 1, written by the version before layout 2) opens,
reads and resumes as it was written, and ``mpc-factory migrate`` copies it into layout 2;
a layout-2 store of 10^6 scenarios is metadata only."""

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import xarray as xr
from typer.testing import CliRunner

from flows.cli import app
from optimal_control.campaign import CampaignSpec
from storage import schema
from storage.integrity import check_store
from storage.store import TrajectoryStore
from tasks.solving import solve_chunk, solve_scenarios

#: Written by commit 670bf59 (schema 3, layout 1): 6 van der Pol scenarios of seed 11,
#: horizon 8, chunks of 2, chunks 0 and 2 solved, chunk 1 pending.
SCHEMA_3_STORE = Path(__file__).parent / "data" / "schema3.zarr"
SCHEMA_3_SPEC = CampaignSpec(model="van_der_pol", n_scenarios=6, seed=11, horizon=8)


def _files(path) -> dict[str, bytes]:
    return {str(f.relative_to(path)): f.read_bytes() for f in Path(path).rglob("*") if f.is_file()}


def test_a_schema_3_store_opens_reads_and_resumes_as_it_was_written(tmp_path):
    url = tmp_path / "schema3.zarr"
    shutil.copytree(SCHEMA_3_STORE, url)
    before = _files(url)
    store = TrajectoryStore.open_or_create(str(url), SCHEMA_3_SPEC, chunk_size=2)
    assert store.layout == 1 and "store_layout" not in store.attrs
    assert store.pending_chunks() == [1] and store.done_chunks() == {0, 2}
    assert store.counts() == {"pending": 2, "solved": 4, "solved_on_fallback": 0, "failed": 0}
    ds = xr.open_zarr(str(url))
    assert ds["x"].encoding["chunks"] == (2, 9, 2) and ds["x"].encoding.get("shards") is None
    solve_chunk(str(url), 1)
    assert store.pending_chunks() == []
    after = _files(url)
    # Nothing stored before is lost or changed, apart from the resumed chunk's objects
    # (written, or removed where they equal the fill value, as zarr does) and the
    # consolidated metadata; no layout-2 object appears.
    changed = {name for name in set(before) | set(after) if before.get(name) != after.get(name)}
    assert all(name == "zarr.json" or name.split("/")[1:3] == ["c", "1"] for name in changed), changed
    assert "status/c/1" in changed and not any(schema.WORK_UNIT_INDEX in name for name in after)
    assert json.loads(after["zarr.json"])["attributes"] == json.loads(before["zarr.json"])["attributes"]
    ds = xr.open_zarr(str(url)).load()
    expected = solve_scenarios(SCHEMA_3_SPEC, np.arange(2, 4))
    np.testing.assert_array_equal(ds["x"].values[2:4], expected.x)
    np.testing.assert_array_equal(ds["status"].values, np.full(6, schema.SOLVED))
    report = check_store(str(url), sample=2)
    assert report.ok, report.findings


def test_creating_a_million_scenario_store_writes_no_per_scenario_chunk(tmp_path):
    """Creation writes metadata and the coordinates (``scenario`` in chunks of 10^6): the
    same objects as for a store of 10 scenarios, none of any per-scenario variable."""
    objects = {}
    for n in (10, 1_000_000):
        url = tmp_path / f"n{n}.zarr"
        started = time.perf_counter()
        store = TrajectoryStore.create(str(url), CampaignSpec(model="van_der_pol", n_scenarios=n, horizon=5), 1_000)
        took = time.perf_counter() - started
        objects[n] = sorted(str(f.relative_to(url)) for f in url.rglob("*") if f.is_file())
        print(f"{n} scenarios: created in {took:.2f} s, {len(objects[n])} files; plan {len(store.pending_chunks())}")
    assert objects[10] == objects[1_000_000]
    data = [name for name in objects[1_000_000] if os.path.basename(name) != "zarr.json"]
    coordinates = ("scenario", "time", "state", "input", "output", "param", "outcome")
    assert {name.split("/")[0] for name in data} <= set(coordinates), data
    assert store.counts() == {"pending": 1_000_000, "solved": 0, "solved_on_fallback": 0, "failed": 0}
    assert store.pending_chunks() == list(range(1_000))


def test_migrate_copies_a_schema_3_store_into_layout_2_and_the_copy_resumes(tmp_path):
    source, target = tmp_path / "schema3.zarr", tmp_path / "layout2.zarr"
    shutil.copytree(SCHEMA_3_STORE, source)
    before = _files(source)
    result = CliRunner().invoke(app, ["migrate", str(source), str(target)], env={"COLUMNS": "300"})
    assert result.exit_code == 0, result.output
    assert _files(source) == before  # the source is only read
    migrated = TrajectoryStore(str(target))
    assert migrated.layout == schema.STORE_LAYOUT and migrated.chunk_size == 2
    assert migrated.pending_chunks() == [1] and migrated.counts() == TrajectoryStore(str(source)).counts()
    old, new = (xr.open_zarr(str(url)).load() for url in (source, target))
    done = np.r_[0:2, 4:6]
    for name in (*schema.RESULT_VARIABLES, "status", "x0", "w", "w_redraws"):
        np.testing.assert_array_equal(new[name].values[done], old[name].values[done], err_msg=name)
    assert "pending': 2" in result.output
    again = CliRunner().invoke(app, ["migrate", str(source), str(target)])  # nothing left to copy
    assert again.exit_code == 0 and TrajectoryStore(str(target)).pending_chunks() == [1]
    solve_chunk(str(target), 1)
    report = check_store(str(target), sample=2)
    assert report.ok and report.counts["pending"] == 0, report.findings


def test_migrate_refuses_a_store_that_is_already_layout_2(tmp_path, small_spec):
    url = str(tmp_path / "new.zarr")
    TrajectoryStore.create(url, small_spec, chunk_size=4)
    result = CliRunner().invoke(app, ["migrate", url, str(tmp_path / "other.zarr")], env={"COLUMNS": "300"})
    assert result.exit_code != 0 and "source: " in result.output and "only layout 1 is migrated" in result.output
    assert not (tmp_path / "other.zarr").exists()
