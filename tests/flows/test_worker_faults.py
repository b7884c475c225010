"""Worker faults: a real ``dask worker`` process SIGKILLed while the generate flow's chunks
are in flight. Dask reschedules what the dead worker held, chunk writes are idempotent,
and the store ends equal to a clean run's, every chunk finished exactly once."""

from __future__ import annotations

import contextvars
import os
import signal
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from xarray.testing import assert_identical

from flows.config import GenerateConfig
from flows.generate import generate
from storage import schema
from storage.store import TrajectoryStore
from tasks.solving import solve_chunk
from tests.flows.conftest import comparable

#: Tiny and reactor-free: 40 van der Pol scenarios in 20 chunks of 2.
CAMPAIGN = dict(model="van_der_pol", n_scenarios=40, seed=11, horizon=20)
CHUNK_SIZE = 2
KILL_AFTER_SCENARIOS = 4  # two chunks written: the campaign is under way


def _clean_store(path) -> str:
    """The same campaign solved chunk by chunk in this process: no Dask, no fault."""
    spec = GenerateConfig(**CAMPAIGN, store=str(path)).campaign
    store = TrajectoryStore.create(str(path), spec, chunk_size=CHUNK_SIZE)
    for chunk in range(store.n_chunks):
        solve_chunk(str(path), chunk)
    return str(path)


def _written(path) -> int:
    try:
        return int(np.sum(TrajectoryStore(str(path)).status() != schema.PENDING))
    except (ValueError, FileNotFoundError, KeyError):
        return 0  # not there yet, or its template is being written


def _chunk_transitions(client) -> list[tuple[str, str, str, str]]:
    """(key, start, finish, stimulus) of every solve-chunk key the scheduler moved."""

    def read(dask_scheduler):
        return [
            (str(t.key), t.start, t.finish, t.stimulus_id)
            for t in dask_scheduler.transition_log
            if str(t.key).startswith("solve-chunk-")
        ]

    return client.run_on_scheduler(read)


def _chunk(key: str) -> int:
    return int(key.split("-")[2])  # solve-chunk-{chunk}-{run}-{attempt}


@pytest.mark.parametrize("victim", ["worker", "worker and its nanny"])
def test_sigkilled_worker_mid_campaign_leaves_the_store_of_a_clean_run(victim, prefect_server, dask_cluster, tmp_path):
    """``worker``: the worker process dies, its nanny starts a new one. ``worker and its
    nanny``: the whole ``dask worker`` is gone, the other worker finishes the campaign."""
    from distributed import Client

    clean = _clean_store(tmp_path / "clean.zarr")
    path = tmp_path / "faulted.zarr"
    config = GenerateConfig(**CAMPAIGN, store=str(path), chunk_size=CHUNK_SIZE, dask_address=dask_cluster)
    n_chunks = CAMPAIGN["n_scenarios"] // CHUNK_SIZE

    with Client(dask_cluster, timeout=30) as client:
        pids = client.run(os.getpid)  # worker address -> worker process
        nannies = client.run(os.getppid)  # -> the `dask worker` process that started it
        with ThreadPoolExecutor(1) as pool:
            # The flow's thread reports to the session's server: Prefect's settings live in a context
            # variable, which a pool thread does not inherit (without the copy it started an
            # ephemeral server of its own, stopped at exit after pytest's output had closed).
            run = pool.submit(contextvars.copy_context().run, generate, config, return_state=True)
            deadline = time.monotonic() + 120
            while _written(path) < KILL_AFTER_SCENARIOS:
                assert not run.done(), run.result()
                assert time.monotonic() < deadline, "no chunk written in 120 s"
                time.sleep(0.005)
            # The victim: a worker holding a chunk right now (executing or next in its queue).
            # Between two windows of submissions no worker may hold one for a moment: look again.
            victim_address = None
            while victim_address is None:
                assert not run.done(), "the kill came too late: the campaign finished"
                holding = {
                    address: [key for key in keys if str(key).startswith("solve-chunk-")]
                    for address, keys in client.processing().items()
                }
                victim_address = next((address for address, keys in holding.items() if keys), None)
            written_at_kill = _written(path)
            os.kill(pids[victim_address], signal.SIGKILL)
            if victim == "worker and its nanny":
                os.kill(nannies[victim_address], signal.SIGKILL)  # stays a zombie until the fixture's killpg
            state = run.result(timeout=120)
        transitions = _chunk_transitions(client)

    assert written_at_kill < CAMPAIGN["n_scenarios"], "the kill came too late: every chunk was written"
    assert state.is_completed(), state.message
    summary = state.result()
    # No chunk lost, none counted twice: each of the 20 finished once, 40 scenarios solved.
    assert summary["chunks_solved"] == list(range(n_chunks))
    assert summary["chunks_failed"] == []
    assert summary["scenarios_solved"] == CAMPAIGN["n_scenarios"]
    assert summary["counts"] == TrajectoryStore(clean).counts()
    # Every chunk finished; the only ones run more than once are those the dead worker
    # held: in flight, or finished with a result not yet gathered (a result lives on its
    # worker), which Dask reruns or the flow resubmits. A rerun rewrites the same bytes,
    # so the store holds each scenario once either way.
    runs = Counter(_chunk(key) for key, start, finish, _ in transitions if (start, finish) == ("processing", "memory"))
    assert sorted(runs) == list(range(n_chunks))
    taken_back = {
        _chunk(key): start
        for key, start, finish, stimulus in transitions
        if finish == "released" and stimulus.startswith("handle-worker-cleanup")
    }
    rerun = sorted(chunk for chunk, count in runs.items() if count > 1)
    assert set(rerun) <= set(taken_back), (rerun, taken_back)
    # The kill hit work in flight: the scheduler took a running or queued chunk back.
    assert "processing" in taken_back.values(), f"no chunk was in flight on the killed worker: {taken_back}"
    print(
        f"killed the {victim} at {written_at_kill}/{CAMPAIGN['n_scenarios']} scenarios written; "
        f"taken back from it: {len(taken_back)} chunks "
        f"({sum(s == 'processing' for s in taken_back.values())} in flight); "
        f"chunk runs {sum(runs.values())} for {n_chunks} chunks (run again: {rerun}); "
        f"summary: {len(summary['chunks_solved'])} chunks, {summary['scenarios_solved']} scenarios"
    )
    assert_identical(comparable(path), comparable(clean))
