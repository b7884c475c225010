"""Prefect tasks: thin wrappers over :mod:`tasks.solving` and :mod:`tasks.sweeping`.

:func:`solve_chunks_task` is what the generate flow runs: one Prefect task for all the
pending chunks of a run, which submits each chunk to the run's Dask cluster as a plain
Dask task (:func:`tasks.solving.solve_chunk`, found through
:func:`prefect_dask.get_dask_client`).  Prefect's own task machinery (a task run, its
states and events, settings shipped to the worker) costs about 0.5 s per task on a
2-core machine, as long as several solves; a plain Dask task costs milliseconds, so the
chunk can stay small for balance and resume while Prefect still records the run, its
failures and a progress artifact (updated at most once a second by the generate flow).
The chunks go to Dask a window at a time (:class:`_SubmissionWindow`: a few per worker in
flight), so the client, the scheduler and this task hold a bounded number of futures
whatever the campaign's size.

:func:`solve_chunk_task` (one Prefect task per chunk, run on a Dask worker) is the
former dispatch, kept for a single chunk and as the baseline of
``benchmarks/orchestration.py``.

A chunk's body runs in a Dask worker process: :func:`tasks.solving.solve_chunk`
builds (and caches, per process) its CasADi solver there, writes its region of the
store, and returns a small dict summary, never arrays.  Re-running a chunk rewrites
the same bytes, so the retry is safe.
"""

from __future__ import annotations

import collections
import errno
import math
import time
import uuid
from collections.abc import Callable, Iterator
from typing import NoReturn

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from tasks import baselines, certify
from tasks.solving import PlantBuildFailed, solve_chunk
from tasks.sweeping import run_cell

#: Times a chunk is submitted in one run before it counts as failed: once, then one
#: retry (on any worker; a rerun of the flow resumes whatever is still pending).
CHUNK_ATTEMPTS = 2


class ChunksFailed(RuntimeError):
    """Some chunks failed on every attempt; the others are written."""

    def __init__(self, failed: list[int], solved: list[dict], messages: dict[int, str]):
        self.failed, self.solved, self.messages = sorted(failed), solved, messages
        super().__init__(
            f"chunks {self.failed} failed after {CHUNK_ATTEMPTS} attempts: "
            + "; ".join(f"{chunk}: {messages[chunk]}" for chunk in self.failed)
        )


class RunStopped(RuntimeError):
    """A chunk failed for a reason no retry can fix (a full disk, a read-only or forbidden
    store, a model this process lacks); the run stopped at once, the rest is kept."""


class PlantFailed(RunStopped):
    """The run stopped because the plant's code fails on the workers (its module cannot
    be imported there, or its OCP cannot be built): the user's code to fix, not a retry."""


#: OSError codes no retry fixes, with what the one line tells the user to do.
_HOPELESS_ERRNO = {
    errno.ENOSPC: "no space left on the store's filesystem: free space there",
    errno.EDQUOT: "the disk quota of the store's filesystem is exceeded: free space or raise the quota",
    errno.EROFS: "the store's filesystem is read-only: remount it read-write or use another --store",
    errno.EACCES: "permission denied on the store: give this user write access or use another --store",
    errno.EPERM: "operation not permitted on the store: give this user write access or use another --store",
}


def hopeless(error: BaseException) -> str | None:
    """The cause and its fix, in words, when retrying ``error`` cannot help; None when a
    retry might (a lost worker, a transient storage error, a solver crash)."""
    from plants.model import ModelNotAvailable
    from storage.lease import LeaseLost

    if isinstance(error, LeaseLost | ModelNotAvailable | PlantBuildFailed):
        return " ".join(str(error).split())
    if isinstance(error, OSError) and error.errno in _HOPELESS_ERRNO:
        where = f" ({error.filename})" if error.filename else ""
        return f"{_HOPELESS_ERRNO[error.errno]}{where} [{error.strerror or errno.errorcode[error.errno]}]"
    cause = error.__cause__ or error.__context__
    return hopeless(cause) if cause is not None and cause is not error else None


def _solve_chunks_run_name() -> str:
    from prefect.runtime import task_run

    chunks = task_run.parameters["chunks"]
    return f"solve-{len(chunks)}-chunks"


@task(
    name="solve-chunks",
    task_run_name=_solve_chunks_run_name,
    retries=0,  # each chunk is retried on its own, below; a task retry would redo them all
    cache_policy=NO_CACHE,  # a chunk's work is in the store, not in a cached result
    persist_result=False,
    log_prints=False,
)
def solve_chunks_task(
    store_url: str,
    chunks: list[int],
    storage_options: dict | None = None,
    on_finished: Callable[[list[dict]], None] | None = None,
    fence=None,
) -> list[dict]:
    """Solve and write ``chunks`` on the run's Dask cluster, handed out in the order given,
    a window of a few per worker at a time.

    Calls ``on_finished(results)`` as chunks finish, with every chunk that finished
    since the last call (``ok`` False for a chunk that failed on every attempt), so a
    caller can follow every chunk without one API call per chunk when several finish
    together.  Returns each solved chunk's ``KEPT_PER_CHUNK``; raises :class:`ChunksFailed`
    after all chunks finished if any failed.

    A chunk that fails for a reason no retry can fix (:func:`hopeless`: a full disk, a
    lost lease, ...) is not retried: the chunks not yet finished are cancelled and the
    run stops with :class:`RunStopped` (or the lease's own ``LeaseLost``), naming the
    cause.  ``fence`` (:class:`storage.lease.Fence`) travels with every chunk, and is
    checked here as chunks finish, so a run whose lease was taken over stops.
    """
    from prefect_dask import get_dask_client

    with get_dask_client() as client:
        dispatch = _ChunkDispatch(client, store_url, storage_options, fence)
        window = _SubmissionWindow(dispatch, chunks)
        for batch in window.batches():
            done = []
            for future in batch:
                chunk = dispatch.owners.pop(future.key)
                if future.status == "finished":
                    done.append(dispatch.solved_one(future))
                    continue
                error = chunk_failure(future)
                cause = hopeless(error)
                if cause is not None:
                    window.cancel()
                    _stop_run(store_url, chunk, error, cause, done, on_finished)
                if dispatch.retries(chunk, error):
                    window.resubmit(chunk)
                else:
                    done.append(dispatch.failed_one(chunk, error))
            if done and on_finished is not None:
                on_finished(done)
            if fence is not None:
                try:
                    fence.check("handing out its next chunk")
                except Exception:
                    window.cancel()
                    raise
            window.refill()
    if dispatch.failed:
        raise ChunksFailed(dispatch.failed, dispatch.solved, dispatch.messages)
    return dispatch.solved


#: Chunks in flight per worker thread: enough that a worker finding its next chunk never waits
#: for this loop (the scheduler hands one out as soon as the worker is free), few enough
#: that the scheduler, the client and the Prefect task hold a bounded number of futures
#: whatever the campaign's size.
IN_FLIGHT_PER_WORKER = 4
#: The least chunks in flight, while a cluster has no worker yet (Slurm jobs queued).
MIN_IN_FLIGHT = 8
#: Seconds between two looks at the cluster's worker count (an adaptive cluster changes it).
WORKER_COUNT_INTERVAL = 2.0


class _SubmissionWindow:
    """The chunks of a run, handed to Dask a window at a time, in the order given.

    At most ``IN_FLIGHT_PER_WORKER`` times the cluster's worker threads (at least
    ``MIN_IN_FLIGHT``) chunks are submitted and not yet finished; each batch of finished
    chunks is refilled from the rest.  Retries go first, so a retried chunk does not wait
    behind the whole campaign."""

    def __init__(self, dispatch: _ChunkDispatch, chunks: list[int]):
        from distributed import as_completed

        self.dispatch = dispatch
        self.waiting: collections.deque[int] = collections.deque(chunks)
        self.finished = as_completed([], loop=dispatch.client.loop, raise_errors=False)
        self._limit, self._looked = MIN_IN_FLIGHT, -math.inf
        self.refill()

    def limit(self) -> int:
        now = time.monotonic()
        if now - self._looked >= WORKER_COUNT_INTERVAL:
            # Task slots, not workers: a worker of several threads takes as many chunks at once.
            slots = sum(self.dispatch.client.nthreads().values())
            self._limit, self._looked = max(MIN_IN_FLIGHT, IN_FLIGHT_PER_WORKER * slots), now
        return self._limit

    def refill(self) -> None:
        room = self.limit() - self.finished.count()
        while room > 0 and self.waiting:
            self.finished.add(self.dispatch.submit(self.waiting.popleft()))
            room -= 1

    def resubmit(self, chunk: int) -> None:
        self.waiting.appendleft(chunk)

    def batches(self) -> Iterator[list]:
        """Finished futures, a batch at a time, until nothing is in flight or waiting."""
        while self.finished.count() or self.waiting:
            if not self.finished.count():
                self.refill()
            yield self.finished.next_batch(block=True)

    def cancel(self) -> None:
        """Cancel what is in flight; what was never submitted never runs."""
        self.waiting.clear()
        self.dispatch.client.cancel(list(self.finished.futures))


def chunk_failure(future) -> BaseException:
    """Why a chunk's Dask future did not finish: its exception, or, for a future that ended
    without one (the scheduler cancels a task whose worker was SIGKILLed at the wrong
    moment), an error saying so, which a retry may fix."""
    error = future.exception()
    if error is None:
        return RuntimeError(f"the chunk's Dask task ended {future.status} without a result or an error (a lost worker)")
    return error


def _message(error: BaseException) -> str:
    return f"{type(error).__name__}: {error}"


#: What the run keeps of each solved chunk's summary (the listeners get all of it).
KEPT_PER_CHUNK = ("chunk", "scenarios", "wall_time")


class _ChunkDispatch:
    """The chunks of one run on its Dask cluster: what was submitted, how often, and how
    each ended."""

    def __init__(self, client, store_url: str, storage_options: dict | None, fence):
        self.client, self.store_url, self.storage_options, self.fence = client, store_url, storage_options, fence
        self.run = uuid.uuid4().hex[:8]  # keys are unique per run: a rerun must not reuse results
        self.attempts: dict[int, int] = {}
        self.owners: dict[str, int] = {}  # future key -> chunk
        self.solved: list[dict] = []
        self.failed: list[int] = []
        self.messages: dict[int, str] = {}
        self.logger = get_run_logger()

    def submit(self, chunk: int):
        self.attempts[chunk] = self.attempts.get(chunk, 0) + 1
        future = self.client.submit(
            solve_chunk,
            self.store_url,
            chunk,
            self.storage_options,
            self.fence,
            key=f"solve-chunk-{chunk}-{self.run}-{self.attempts[chunk]}",
            pure=False,
        )
        self.owners[future.key] = chunk
        return future

    def solved_one(self, future) -> dict:
        summary = future.result()
        # What a run's summary reads, and no more: a run keeps one record per chunk.
        self.solved.append({name: summary[name] for name in KEPT_PER_CHUNK})
        return {**summary, "ok": True}

    def retries(self, chunk: int, error: BaseException) -> bool:
        """Whether a failed chunk has an attempt left (the caller resubmits it)."""
        if self.attempts[chunk] >= CHUNK_ATTEMPTS:
            return False
        self.logger.warning(
            "chunk %d failed (attempt %d of %d), retrying: %s",
            chunk,
            self.attempts[chunk],
            CHUNK_ATTEMPTS,
            _message(error),
        )
        return True

    def failed_one(self, chunk: int, error: BaseException) -> dict:
        message = _message(error)
        self.logger.error("chunk %d failed after %d attempts: %s", chunk, CHUNK_ATTEMPTS, message)
        self.failed.append(chunk)
        self.messages[chunk] = message
        return {"chunk": chunk, "ok": False, "message": message}


def _stop_run(
    store_url: str,
    chunk: int,
    error: BaseException,
    cause: str,
    done: list[dict],
    on_finished: Callable[[list[dict]], None] | None,
) -> NoReturn:
    """End the run on a chunk no retry can help: report it with the batch's other chunks,
    then raise the lease's own ``LeaseLost`` or :class:`RunStopped` naming the cause."""
    from storage.lease import LeaseLost

    get_run_logger().error("chunk %d failed, not retried (no retry can help): %s", chunk, cause)
    if on_finished is not None:
        on_finished([*done, {"chunk": chunk, "ok": False, "message": _message(error)}])
    if isinstance(error, LeaseLost):
        raise error
    stopped = PlantFailed if _plant_failure(error) else RunStopped
    raise stopped(f"chunk {chunk} of {store_url}: {cause}") from None


def _plant_failure(error: BaseException | None) -> bool:
    """Whether ``error`` (or what caused it) is the plant's code failing on the worker."""
    from plants.model import ModelNotAvailable

    seen: set[int] = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, ModelNotAvailable | PlantBuildFailed):
            return True
        seen.add(id(error))
        error = error.__cause__ or error.__context__
    return False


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
def evaluate_cell_task(
    train_url: str,
    ideal_url: str,
    nominal_url: str,
    cell: dict,
    warmup: str = "pad",
    context: dict | None = None,
    export_to: str | None = None,
) -> dict:
    """Derive, fit and evaluate one sweep cell (exporting its controller when asked);
    solves no NLP."""
    return run_cell(train_url, ideal_url, nominal_url, cell, warmup=warmup, context=context, export_to=export_to)


@task(
    name="fit-baseline-feedbacks",
    retries=1,
    retry_delay_seconds=2,
    cache_policy=NO_CACHE,  # the manifest on disk is the cache
    persist_result=False,
)
def fit_feedbacks_task(
    train_url: str,
    nominal_url: str,
    directory: str,
    M: int,
    m: int,
    learner: str,
    seed: int,
    design: dict | None = None,
) -> dict:
    """Fit and export the learned feedbacks the baselines stage compares; their manifest."""
    return baselines.fit_feedbacks(
        train_url, nominal_url, directory, M=M, m=m, learner=learner, seed=seed, design=design
    )


def _chunk_run_name(stage: str) -> Callable[[], str]:
    """A chunk task's run name: the stage and its first and last scenario."""

    def name() -> str:
        from prefect.runtime import task_run

        scenarios = task_run.parameters["scenarios"]
        return f"{stage}-{scenarios[0]}-{scenarios[-1]}"

    return name


def _chunk_task(name: str, stage: str):
    """A closed-loop chunk's task: retried once, its record on disk is its result."""
    return task(
        name=name,
        task_run_name=_chunk_run_name(stage),
        retries=1,
        retry_delay_seconds=2,
        cache_policy=NO_CACHE,  # finished chunks are recorded on disk
        persist_result=False,
    )


@_chunk_task("baseline-chunk", "baselines")
def baseline_chunk_task(
    ideal_url: str,
    nominal_url: str,
    scenarios: list[int],
    manifest: dict,
    settings: dict,
    directory: str,
    key: str,
    context: dict,
) -> dict:
    """Every controller on one chunk of validation scenarios; writes its record."""
    return baselines.run_chunk(ideal_url, nominal_url, scenarios, manifest, settings, directory, key, context)


@_chunk_task("certify-chunk", "certify")
def certify_chunk_task(scenarios: list[int], job: dict) -> dict:
    """The certified controller, the replay (and the CE NMPC) on one chunk (``job``: the
    other arguments of :func:`tasks.certify.run_chunk`); writes its record."""
    certify.run_chunk(scenarios=scenarios, **job)
    return {"key": job["key"], "scenarios": len(scenarios)}
