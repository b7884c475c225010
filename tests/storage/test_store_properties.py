"""Property-based check of the writer: the chunks (work units, one shard each) of a campaign
written by several writers at once in any order, under any chunk size, give the store that
writing them one scenario at a time in order gives (the same arrays, values, dtypes, fill
values and attributes), apart from the chunking itself; and the planner never hands two
writers one shard."""

import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import fields

import numpy as np
import pytest
import zarr
from hypothesis import given, settings

from optimal_control.campaign import CampaignSpec
from storage import schema
from storage.store import ChunkResults, TrajectoryStore
from tasks.solving import solve_scenarios
from tests.storage.conftest import CHUNKING_ATTRS
from tests.strategies import chunkings_orders_and_writers

N_SCENARIOS = 6
SPEC = CampaignSpec(model="van_der_pol", n_scenarios=N_SCENARIOS, seed=11, horizon=8)


@pytest.fixture(scope="module")
def solved():
    """Every scenario solved once: each store of this module is written from these very
    results (a re-solve would differ in solve_time, which is measured)."""
    return solve_scenarios(SPEC, np.arange(N_SCENARIOS))


def _rows(results: ChunkResults, start: int, stop: int) -> ChunkResults:
    """Rows [start, stop) of the results, without the plan (the store draws it again)."""
    return ChunkResults(**{f.name: getattr(results, f.name)[start:stop] for f in fields(results) if f.name != "draws"})


def _write(url: str, results: ChunkResults, chunk_size: int, order, writers: int = 1) -> TrajectoryStore:
    """Chunks written in ``order`` by ``writers`` threads at once (each a whole chunk)."""
    store = TrajectoryStore.create(url, SPEC, chunk_size=chunk_size)
    with ThreadPoolExecutor(writers) as pool:
        for done in [
            pool.submit(store.write_chunk, chunk, _rows(results, *store.chunk_bounds(chunk))) for chunk in order
        ]:
            done.result()
    return store


def _contents(url: str) -> dict:
    """Every array of the store with what a reader gets from it, and the group's attributes;
    the per-work-unit arrays (one row per chunk: chunking) as their totals."""
    group = zarr.open_group(url, mode="r")
    per_unit = (schema.WORK_UNIT_INDEX, schema.UNATTEMPTED_MARKS)
    arrays = {
        name: (array.dtype, array.shape, array.fill_value, dict(array.attrs), array[...])
        for name, array in group.arrays()
        if name not in per_unit
    }
    totals = np.asarray(group[schema.WORK_UNIT_INDEX][...]).sum(axis=0)
    if schema.UNATTEMPTED_MARKS in group:
        totals = np.append(totals, np.asarray(group[schema.UNATTEMPTED_MARKS][...]).sum())
    attrs = {name: value for name, value in group.attrs.items() if name not in CHUNKING_ATTRS}
    return {"arrays": arrays, "attrs": attrs, "index_totals": totals}


def _assert_same(got: dict, expected: dict) -> None:
    assert got["attrs"] == expected["attrs"]
    np.testing.assert_array_equal(got["index_totals"], expected["index_totals"])
    assert sorted(got["arrays"]) == sorted(expected["arrays"])
    for name, (dtype, shape, fill, attrs, values) in expected["arrays"].items():
        got_dtype, got_shape, got_fill, got_attrs, got_values = got["arrays"][name]
        assert (got_dtype, got_shape, got_attrs) == (dtype, shape, attrs), name
        np.testing.assert_array_equal(np.asarray(got_fill), np.asarray(fill), err_msg=name)
        np.testing.assert_array_equal(got_values, values, err_msg=name)  # NaN equals NaN here


@pytest.fixture(scope="module")
def in_order(solved, tmp_path_factory):
    url = str(tmp_path_factory.mktemp("in-order") / "store.zarr")
    _write(url, solved, chunk_size=1, order=range(N_SCENARIOS))
    return _contents(url)


@settings(max_examples=10, deadline=None)
@given(case=chunkings_orders_and_writers(N_SCENARIOS))
def test_chunks_written_by_many_writers_in_any_order_give_the_store_written_in_order(solved, in_order, case):
    chunk_size, order, writers = case
    with tempfile.TemporaryDirectory() as directory:
        url = f"{directory}/store.zarr"
        store = _write(url, solved, chunk_size, order, writers)
        assert store.pending_chunks() == []
        assert store.counts() == {
            "pending": 0,
            **{m: int(np.sum(solved.status == c)) for c, m in enumerate(schema.STATUS_MEANINGS) if c},
        }
        _assert_same(_contents(url), in_order)


@pytest.mark.parametrize("chunk_size", [1, 4, 5, 600, 1000])
def test_every_chunk_is_one_shard_of_every_variable_so_no_two_writers_share_an_object(tmp_path, chunk_size):
    """What a writer writes is its chunk's own objects: the chunks tile the scenarios, each
    on shard boundaries of every per-scenario array, and the index holds one object per chunk."""
    spec = CampaignSpec(model="van_der_pol", n_scenarios=2_003, seed=1, horizon=3)
    store = TrajectoryStore.create(str(tmp_path / "s.zarr"), spec, chunk_size=chunk_size)
    bounds = [store.chunk_bounds(chunk) for chunk in store.pending_chunks()]
    assert bounds[0][0] == 0 and bounds[-1][1] == spec.n_scenarios
    assert all(stop == next_start for (_, stop), (next_start, _) in zip(bounds, bounds[1:], strict=False))
    group = zarr.open_group(store.url, mode="r")
    per_scenario = [name for name, array in group.arrays() if array.metadata.dimension_names[0] == "scenario"]
    assert {"x", "u", "y", "x0", "w", "status", "cost"} <= set(per_scenario)
    for name in per_scenario:
        if name == "scenario":
            continue  # the coordinate, written once at creation, never by a unit
        array = group[name]
        assert array.shards[0] == store.chunk_size, name
        assert store.chunk_size % array.chunks[0] == 0 and array.chunks[0] == store.read_chunk_size, name
    assert group[schema.WORK_UNIT_INDEX].chunks == (1, len(schema.INDEX_OUTCOMES))
    assert group[schema.WORK_UNIT_INDEX].shape[0] == store.n_chunks


def test_the_comparison_sees_a_missing_chunk(solved, in_order, tmp_path):
    """The property's comparison can fail: a store with its last chunk unwritten differs."""
    url = str(tmp_path / "partial.zarr")
    _write(url, solved, chunk_size=2, order=[0, 1])
    with pytest.raises(AssertionError):
        _assert_same(_contents(url), in_order)


KILL_ORDER = [3, 0, 5, 1, 4, 2]

WRITER = """
import sys, numpy as np
from storage.store import ChunkResults, TrajectoryStore
url, results_path = sys.argv[1], sys.argv[2]
results = np.load(results_path)
store = TrajectoryStore(url)
for chunk in map(int, sys.argv[3:]):
    start, stop = store.chunk_bounds(chunk)
    store.write_chunk(chunk, ChunkResults(**{name: results[name][start:stop] for name in results.files}))
    print(chunk, flush=True)
"""


def _touched(url: str, n_chunks: int) -> set[int]:
    """Chunks (of one scenario) with any of their objects written: data, status or index."""
    group = zarr.open_group(url, mode="r")
    written = np.isfinite(group["x"][...]).any(axis=(1, 2)) | np.isfinite(group["x0"][...]).any(axis=1)
    written |= group["status"][...] != schema.PENDING
    written[: group[schema.WORK_UNIT_INDEX].shape[0]] |= group[schema.WORK_UNIT_INDEX][...].any(axis=1)
    return set(np.flatnonzero(written[:n_chunks]).tolist())


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.0, 0.004, 0.015])
def test_a_writer_killed_at_any_point_loses_at_most_one_chunk_and_resumes_to_the_identical_store(
    solved, in_order, tmp_path, delay
):
    """A writer process is killed (SIGKILL) at some point after its second commit: the
    store holds whole committed chunks, at most one more chunk in part, and writing the
    pending chunks gives the store written in order."""
    url, results_path = str(tmp_path / "killed.zarr"), str(tmp_path / "results.npz")
    np.savez(results_path, **{f.name: getattr(solved, f.name) for f in fields(solved) if f.name != "draws"})
    store = TrajectoryStore.create(url, SPEC, chunk_size=1)
    writer = subprocess.Popen(
        [sys.executable, "-c", WRITER, url, results_path, *map(str, KILL_ORDER)], stdout=subprocess.PIPE, text=True
    )
    assert writer.stdout is not None
    for _ in range(2):
        writer.stdout.readline()
    time.sleep(delay)
    writer.send_signal(signal.SIGKILL)
    writer.wait()
    done = store.done_chunks()
    assert set(KILL_ORDER[:2]) <= done
    assert done == set(KILL_ORDER[: len(done)]), "commits follow the writing order"
    assert len(_touched(url, store.n_chunks) - done) <= 1
    assert store.pending_chunks() == sorted(set(range(store.n_chunks)) - done)
    for chunk in store.pending_chunks():
        store.write_chunk(chunk, _rows(solved, *store.chunk_bounds(chunk)))
    _assert_same(_contents(url), in_order)
