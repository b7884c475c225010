"""Prefect tasks: thin wrappers over :mod:`tasks.solving` (one chunk per task) and
:mod:`tasks.sweeping` (one sweep cell per task).

The task body runs inside a Dask worker process: :func:`tasks.solving.solve_chunk`
builds (and caches, per process) its CasADi solver there, writes its region of the
store, and returns a small dict summary, never arrays.  Re-running a chunk rewrites
the same bytes, so the retry is safe.
"""

from __future__ import annotations

from prefect import task
from prefect.cache_policies import NO_CACHE

from tasks.solving import solve_chunk
from tasks.sweeping import run_cell


@task(
    name="solve-chunk",
    task_run_name="solve-chunk-{chunk_index}",
    retries=1,
    retry_delay_seconds=2,
    cache_policy=NO_CACHE,  # a chunk's work is in the store, not in a cached result
    persist_result=False,
    log_prints=False,
)
def solve_chunk_task(store_url: str, chunk_index: int, storage_options: dict | None = None) -> dict:
    """Solve and write one chunk of scenarios; returns its counts and solve times."""
    return solve_chunk(store_url, chunk_index, storage_options)


@task(
    name="evaluate-cell",
    task_run_name="cell-M{cell[M]}-m{cell[m]}-nq{cell[n_q]}-{cell[learner]}-s{cell[seed]}",
    retries=1,
    retry_delay_seconds=2,
    cache_policy=NO_CACHE,  # finished cells are recorded by the sweep flow itself
    persist_result=False,
)
def evaluate_cell_task(train_url: str, ideal_url: str, nominal_url: str, cell: dict,
                       warmup: str = "pad", context: dict | None = None) -> dict:
    """Derive, fit and evaluate one sweep cell; solves no NLP."""
    return run_cell(train_url, ideal_url, nominal_url, cell, warmup=warmup, context=context)
