"""Property-based check of the writer: the chunks of a campaign written in any order, under
any chunk size, give the store that writing them one scenario at a time in order gives (the
same arrays, values, dtypes, fill values and attributes), apart from the chunking itself."""

import tempfile
from dataclasses import fields

import numpy as np
import pytest
import zarr
from hypothesis import given, settings

from optimal_control.campaign import CampaignSpec
from storage.store import ChunkResults, TrajectoryStore
from tasks.solving import solve_scenarios
from tests.strategies import chunkings_and_orders

N_SCENARIOS = 6
SPEC = CampaignSpec(model="van_der_pol", n_scenarios=N_SCENARIOS, seed=11, horizon=8)
#: What the chunk size itself changes: its attribute (and the arrays' chunk shapes, not compared).
CHUNKING_ATTRS = {"chunk_size"}


@pytest.fixture(scope="module")
def solved():
    """Every scenario solved once: each store of this module is written from these very
    results (a re-solve would differ in solve_time, which is measured)."""
    return solve_scenarios(SPEC, np.arange(N_SCENARIOS))


def _rows(results: ChunkResults, start: int, stop: int) -> ChunkResults:
    return ChunkResults(**{field.name: getattr(results, field.name)[start:stop] for field in fields(results)})


def _write(url: str, results: ChunkResults, chunk_size: int, order) -> TrajectoryStore:
    store = TrajectoryStore.create(url, SPEC, chunk_size=chunk_size)
    for chunk in order:
        store.write_chunk(chunk, _rows(results, *store.chunk_bounds(chunk)))
    return store


def _contents(url: str) -> dict:
    """Every array of the store with what a reader gets from it, and the group's attributes."""
    group = zarr.open_group(url, mode="r")
    arrays = {
        name: (array.dtype, array.shape, array.fill_value, dict(array.attrs), array[...])
        for name, array in group.arrays()
    }
    attrs = {name: value for name, value in group.attrs.items() if name not in CHUNKING_ATTRS}
    return {"arrays": arrays, "attrs": attrs}


def _assert_same(got: dict, expected: dict) -> None:
    assert got["attrs"] == expected["attrs"]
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
@given(case=chunkings_and_orders(N_SCENARIOS))
def test_chunks_written_in_any_order_give_the_store_written_in_order(solved, in_order, case):
    chunk_size, order = case
    with tempfile.TemporaryDirectory() as directory:
        url = f"{directory}/store.zarr"
        store = _write(url, solved, chunk_size, order)
        assert store.pending_chunks() == []
        _assert_same(_contents(url), in_order)


def test_the_comparison_sees_a_missing_chunk(solved, in_order, tmp_path):
    """The property's comparison can fail: a store with its last chunk unwritten differs."""
    url = str(tmp_path / "partial.zarr")
    _write(url, solved, chunk_size=2, order=[0, 1])
    with pytest.raises(AssertionError):
        _assert_same(_contents(url), in_order)
