"""The generate flow: a campaign's pending chunks, solved on Dask under one Prefect task.

``generate(config)`` opens or creates the store (a store made for another campaign is
refused before anything is written), plans the chunks that still hold a pending
scenario, and solves them on a Dask cluster built from the flow's own parameter by
prefect-dask's :class:`~prefect_dask.DaskTaskRunner`: a temporary ``LocalCluster``
(``workers`` processes, one thread each: IPOPT/MUMPS is not thread-safe) or the
scheduler at ``config.dask_address``.  The task runner is built inside the flow, so a
run launched from the Prefect UI or a deployment honours ``dask_address`` and
``workers`` exactly like a call from Python or the CLI.

Where the time goes, and what hides it (``benchmarks/orchestration.py`` measures it):

- the cluster starts in a background thread as soon as the flow knows there is work,
  and each worker builds the campaign's NLP (:func:`tasks.solving.prepare_solver`)
  while the flow writes the store's template and plans the chunks;
- one Prefect task (:func:`tasks.prefect_tasks.solve_chunks_task`) submits the chunks
  to the cluster as plain Dask tasks, a few per worker in flight at a time: milliseconds
  per chunk instead of Prefect's ~0.5 s per task run, and a bounded number of futures
  however large the campaign; each chunk is retried once on its own;
- chunks are submitted largest first (the short last chunk goes last) and the local
  scheduler hands a worker its next chunk only when it is free, so the run ends with
  the workers finishing together rather than one waiting for the other's queue.

Re-running on the same store resumes: a chunk is done once its ``status`` (written
last) is, so only the chunks left pending are solved again.  A progress artifact
follows the chunks as they finish (at most one update a second); a markdown artifact
sums the run up at the end.

Run as a script (it starts a LocalCluster, hence the ``__main__`` guard)::

    python -m flows.generate '{"model": "van_der_pol", "n_scenarios": 24, "store": "runs/v.zarr"}'
"""

from __future__ import annotations

import multiprocessing
import os
import time
import uuid
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager, suppress
from typing import Any

import dask
import distributed
import distributed.utils
from prefect import flow, get_run_logger
from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    update_progress_artifact,
)
from prefect.context import FlowRunContext
from prefect.futures import as_completed
from prefect.settings import PREFECT_API_URL, temporary_settings
from prefect_dask import DaskTaskRunner

from flows.config import ClusterOptions, GenerateConfig, describe_chunks
from flows.runs import current_run_id, label_this_run, link_resumed
from optimal_control.ocp import check_solver_options
from storage.lease import StoreLease, held
from storage.store import TrajectoryStore
from tasks.prefect_tasks import ChunksFailed, solve_chunks_task
from tasks.solving import prepare_solver

PROGRESS_KEY = "generate-progress"
SUMMARY_KEY = "generate-summary"

# Callbacks of the process that runs the flow (the CLI's progress bar), called once
# when the plan is known and once per finished chunk.  Not a flow parameter: Prefect
# parameters must be JSON, and a remote run has no terminal to draw on.
_listeners: list[Callable[[str, dict], None]] = []


@contextmanager
def listening(callback: Callable[[str, dict], None]) -> Iterator[None]:
    """Call ``callback(event, payload)`` during generate runs in this process.

    Events: ``"planned"`` with ``{"pending": [...], "n_chunks": int, "store": url}``;
    ``"chunk"`` with the chunk's summary (``ok`` False when it failed after retries).
    """
    _listeners.append(callback)
    try:
        yield
    finally:
        _listeners.remove(callback)


def _notify(event: str, payload: dict) -> None:
    for callback in list(_listeners):
        try:
            callback(event, payload)
        except Exception:  # a broken progress bar must not fail the campaign
            pass


def stage_started(name: str, total: int | None = None, unit: str = "chunks") -> None:
    """Tell this process's listeners that a stage without chunk events of its own began
    (the sweep's cells, the deployable controller, the baselines' and the certificate's
    closed loops, the report): ``"stage"`` with ``{"name", "total", "unit"}``; a stage with
    a ``total`` counts its units as they finish (:func:`counted_as_finished`)."""
    _notify("stage", {"name": name, "total": total, "unit": unit})


def counted_as_finished(futures, stage: str, unit: str = "chunks") -> Iterator:
    """Each of ``futures`` as it finishes, its result taken (an error raises), counted as one
    unit of the stage ``stage`` for this process's listeners (the sweep's cells, the
    baselines' and the certificate's closed-loop chunks)."""
    futures = list(futures)
    stage_started(stage, total=len(futures), unit=unit)
    for future in as_completed(futures):
        future.result()
        yield future
        _notify("chunk", {"ok": True})


def task_runner_for(config: ClusterOptions) -> DaskTaskRunner:
    """The Dask task runner ``config`` asks for: its scheduler, Slurm jobs, or a temporary LocalCluster."""
    if config.dask_address:
        return DaskTaskRunner(address=config.dask_address)
    if config.cluster is not None:
        from flows import slurm

        slurm.require_slurm(config.cluster)
        return DaskTaskRunner(
            cluster_class=slurm.CLUSTER_CLASS,
            cluster_kwargs=slurm.cluster_kwargs(config.cluster),
            adapt_kwargs=slurm.adapt_kwargs(config.cluster),
        )
    return DaskTaskRunner(
        cluster_class="distributed.LocalCluster",
        cluster_kwargs={
            "n_workers": config.n_workers,
            "threads_per_worker": 1,  # IPOPT/MUMPS is not thread-safe
            "processes": True,
            "dashboard_address": "127.0.0.1:0",  # this machine only, and never another run's port
        },
    )


@contextmanager
def workers_report_here() -> Iterator[None]:
    """Make the tasks submitted in this block report to this flow run's API.

    Submission ships the settings context to the workers.  Without ``PREFECT_API_URL``
    the flow runs on Prefect's ephemeral server, which lives in this process only; the
    workers would each start their own one, so tell them its URL.
    """
    context = FlowRunContext.get()
    if PREFECT_API_URL.value() or context is None or context.client is None:
        yield
        return
    with temporary_settings(updates={PREFECT_API_URL: str(context.client.api_url).rstrip("/")}):
        yield


def _timing_lines(timings: dict) -> list[str]:
    if "cluster_ready" not in timings:
        return []
    warmup = timings.get("warmup") or []
    return [
        f"Seconds into the run: store planned {timings['planned']:.2f}, cluster ready "
        f"{timings['cluster_ready']:.2f} (started during planning), chunks done "
        f"{timings['chunks_done']:.2f}, cluster closed {timings['cluster_closed']:.2f}; "
        f"workers built their solver in {', '.join(f'{t:.2f}' for t in warmup) or '-'} s.",
        "",
    ]


def _summary_markdown(summary: dict) -> str:
    counts = summary["counts"]
    lines = [
        f"# Campaign `{summary['model']}` — {summary['n_scenarios']} scenarios",
        "",
        f"Store: `{summary['store']}`  ",
        f"Chunks: {describe_chunks(summary['n_scenarios'], summary['chunk_size'])}; "
        f"{len(summary['chunks_solved'])} solved in this run, "
        f"{len(summary['chunks_failed'])} failed, "
        f"{summary['n_chunks'] - len(summary['chunks_pending'])} were already done.  ",
        f"Cluster: {summary['cluster']}; wall time {summary['wall_time']:.2f} s",
        "",
        *_timing_lines(summary.get("timings", {})),
        "| status | scenarios |",
        "|---|---:|",
        *[f"| {name} | {count} |" for name, count in counts.items()],
        "",
    ]
    quantiles = summary["solve_time"]
    if quantiles:
        lines += [
            "| solve time (s) | value |",
            "|---|---:|",
            *[f"| {name} | {value:.4g} |" for name, value in quantiles.items() if name != "n"],
            "",
            f"Solve times over {quantiles['n']} attempted scenarios.",
        ]
    lines += ["", "Open it with `xarray.open_zarr(" + repr(summary["store"]) + ")`."]
    return "\n".join(lines)


#: Modules a LocalCluster's worker processes are forked with, already imported.
WORKER_PRELOAD = ("__main__", "distributed", "tasks.solving")


def local_cluster_settings() -> dict:
    """Dask settings for the temporary LocalCluster, applied while it starts.

    - Worker processes are forked from a forkserver that has imported the main module
      and the solving code once: with ``spawn`` every worker re-imports the program's
      main module (the ``mpc-factory`` script imports the whole CLI, Prefect included:
      seconds per worker on 2 cores, and their exit runs Prefect's exit hooks), then
      the solving stack.  The forkserver lives as long as this process, so the next
      cluster of the same process (``reproduce`` runs several) starts in well under a
      second.  Where there is no forkserver (Windows), Dask's default stays.
    - The scheduler hands a worker its next chunk only once that worker is free (the
      default, 1.1, queues one more on each): the last chunks then go to whichever
      worker frees up first instead of waiting in a busy worker's queue.
    """
    settings = {"distributed.scheduler.worker-saturation": 1.0}
    if "forkserver" in multiprocessing.get_all_start_methods():
        settings["distributed.worker.multiprocessing-method"] = "forkserver"
        with dask.config.set(settings):
            # Dask sets its own preload list on its first use of the forkserver; let it,
            # then name ours (it takes effect if this process's forkserver is not yet running).
            distributed.utils.get_mp_context().set_forkserver_preload(list(WORKER_PRELOAD))
    return settings


class ClusterStartup:
    """The run's Dask cluster, started in a background thread, its workers warmed.

    Starting a LocalCluster takes seconds (worker processes, their imports) and each
    worker then builds and loads the compiled NLP; none of it needs the store, so it
    runs while the flow writes the template and plans.  A warm-up is one Dask task per
    worker known at start (:func:`tasks.solving.prepare_solver`): it runs in the
    worker's one task thread, so the chunks that worker takes wait for it, and it
    solves nothing, so no result depends on which worker warmed up or whether it did.
    """

    def __init__(self, config: ClusterOptions, spec_json: str):
        self._runner = task_runner_for(config)
        self._local = not config.dask_address and config.cluster is None
        self._slurm = config.cluster
        self._tls_settings: dask.config.set | None = None
        if self._local:
            # Forked workers start with the forkserver's environment, as old as the
            # forkserver; give them this process's, as spawned ones would get (a model
            # trusted since, credentials, the compile cache directory).  Variables read
            # when a preloaded module is imported (thread counts of numpy) keep the
            # forkserver's values.
            self._runner.cluster_kwargs["env"] = dict(os.environ)
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="cluster-startup")
        self._warmups: list = []
        self._started = self._pool.submit(self._start, spec_json)

    def _start(self, spec_json: str) -> float:
        started = time.perf_counter()
        self._runner.__enter__()
        with dask.config.set(local_cluster_settings() if self._local else {}):
            client = self._runner.client  # creates the cluster (or connects) on first use
        if self._slurm is not None:
            from flows.slurm import client_tls_settings, wait_for_first_worker

            # The run's certificate for the clients made from the scheduler's address alone
            # (prefect_dask.get_dask_client in the chunks' task), until close().
            self._tls_settings = dask.config.set(client_tls_settings(client.security))
            # Jobs that never start would leave the run waiting forever.
            wait_for_first_worker(client, self._slurm, self._runner.cluster_kwargs["job_name"])
        workers = client.scheduler_info(n_workers=-1)["workers"]
        self._warmups = [
            client.submit(
                prepare_solver,
                spec_json,
                workers=[address],
                pure=False,
                key=f"prepare-solver-{index}-{uuid.uuid4().hex[:8]}",
            )
            for index, address in enumerate(workers)
        ]
        return time.perf_counter() - started

    def wait(self) -> float:
        """Block until the cluster is up (not the warm-ups); its start-up seconds."""
        return self._started.result()

    @property
    def client(self) -> distributed.Client:
        """The task runner's client, once the cluster is up."""
        self.wait()
        return self._runner.client

    def as_current(self):
        """Make the cluster's client the one :func:`prefect_dask.get_dask_client` finds
        in this thread (the task runner's client is nobody's default)."""
        return distributed.Client.as_current(self.client)

    def warmup_seconds(self) -> list[float]:
        """Seconds each worker spent building its solver (those that finished)."""
        return [future.result() for future in self._warmups if future.status == "finished"]

    def close(self) -> None:
        try:
            self._started.result()
        except Exception:  # the start failed: there is nothing more to stop than what started
            pass
        finally:
            self._pool.shutdown()
            for future in self._warmups:
                future.release()
            self._runner.__exit__(None, None, None)
            if self._tls_settings is not None:
                self._tls_settings.__exit__(None, None, None)
            if self._slurm is not None:
                from flows.slurm import remove_credentials

                remove_credentials(self._runner.cluster_kwargs)


def largest_first(store: TrajectoryStore, chunks: list[int]) -> list[int]:
    """``chunks`` with the fuller chunks first (stable): only the short last chunk moves,
    to the end, where it fills the gap while the other workers finish."""

    def size(chunk: int) -> int:
        start, stop = store.chunk_bounds(chunk)
        return stop - start

    return sorted(chunks, key=lambda chunk: -size(chunk))


def _take_lease(config: GenerateConfig) -> tuple[StoreLease, bool]:
    """The store's lease for this run, and whether this run took it (and so releases it).

    One writer per store: a second run refuses here, naming this one (storage.lease).
    The CLI takes the lease before it starts Prefect and the cluster, and offers it to
    this run; a UI or deployment run takes it here, naming its flow run (its argv is
    Prefect's engine)."""
    run_id = current_run_id()
    given = held(config.store)
    if given is not None:
        given.run = run_id and str(run_id)
        given.renew()  # records the run now: a run taking over after a crash learns which it resumes
        return given, False
    context = FlowRunContext.get()
    name = context.flow_run.name if context is not None and context.flow_run is not None else "?"
    lease = StoreLease(
        config.store, config.storage_options, run=run_id and str(run_id), command=f"generate flow run {name}"
    ).acquire()
    return lease, True


def _open_and_plan(config: GenerateConfig) -> tuple[TrajectoryStore, list[int], ClusterStartup | None]:
    """The store (created if new), its pending chunks in submission order, and the cluster
    started as soon as there is work (for a new store, before its template is written)."""
    startup = None
    if not TrajectoryStore.exists(config.store, config.storage_options):
        startup = ClusterStartup(config, config.campaign.to_json())
    try:
        store = TrajectoryStore.open_or_create(config.store, config.campaign, config.chunk_size, config.storage_options)
        pending = largest_first(store, store.pending_chunks())
        if pending and startup is None:
            startup = ClusterStartup(config, store.spec.to_json())
    except BaseException:
        if startup is not None:
            startup.close()
        raise
    return store, pending, startup


#: Seconds between two updates of the progress artifact: one API call per finished chunk
#: would load the Prefect server in proportion to the campaign, not to its duration.
PROGRESS_INTERVAL = 1.0


class _ChunkProgress:
    """The run's progress artifact and listeners, following chunks as they finish.

    The listeners hear of every chunk; the artifact is updated at most once per
    ``PROGRESS_INTERVAL`` seconds, and once more by :meth:`flush` at the end."""

    def __init__(self, store: TrajectoryStore, pending: list[int]):
        self.url, self.n_chunks = store.url, store.n_chunks
        self.done, self.failures = self.n_chunks - len(pending), 0
        self.artifact = create_progress_artifact(
            progress=100.0 * self.done / self.n_chunks,
            key=PROGRESS_KEY,
            description=f"Chunks of {self.url} written ({self.done} of {self.n_chunks} at start).",
        )
        self.shown, self.updated = self.done, time.monotonic()

    def __call__(self, results: list[dict]) -> None:
        self.done += len(results)
        self.failures += sum(not result["ok"] for result in results)
        if time.monotonic() - self.updated >= PROGRESS_INTERVAL:
            self.flush()
        for result in results:
            _notify("chunk", result)

    def flush(self) -> None:
        """Show the chunks finished so far, if the artifact does not yet."""
        if self.shown == self.done:
            return
        update_progress_artifact(
            artifact_id=self.artifact,
            progress=100.0 * self.done / self.n_chunks,
            description=f"Chunks of {self.url} finished: {self.done} of {self.n_chunks} ({self.failures} failed).",
        )
        self.shown, self.updated = self.done, time.monotonic()


def _solve_pending(
    config: GenerateConfig,
    store: TrajectoryStore,
    pending: list[int],
    startup: ClusterStartup,
    lease: StoreLease,
    run_started: float,
) -> tuple[list[dict], list[int], dict[str, Any]]:
    """Solve ``pending`` on the started cluster: (summaries of the solved chunks, failed
    chunks, timings: the cluster's start-up seconds and seconds into the run)."""
    timings: dict[str, Any] = {"cluster_start": startup.wait(), "cluster_ready": time.perf_counter() - run_started}
    progress = _ChunkProgress(store, pending)
    failed: list[int] = []
    try:
        with startup.as_current():
            solved = solve_chunks_task(store.url, pending, config.storage_options, progress, fence=lease.fence())
    except ChunksFailed as error:
        solved, failed = error.solved, error.failed
    except BaseException:
        with suppress(Exception):  # the run's own error is the one to report
            progress.flush()
        raise
    progress.flush()
    timings["chunks_done"] = time.perf_counter() - run_started
    timings["warmup"] = startup.warmup_seconds()
    return solved, failed, timings


def _summary(
    config: GenerateConfig,
    store: TrajectoryStore,
    pending: list[int],
    outcome: tuple[list[dict], list[int]],
    resumes: str | None,
    timings: dict[str, Any],
) -> dict[str, Any]:
    solved, failed = outcome
    return {
        "store": store.url,
        "model": store.spec.model,
        "n_scenarios": store.n_scenarios,
        "chunk_size": store.chunk_size,
        "n_chunks": store.n_chunks,
        "cluster": config.cluster_description,
        "resumes": resumes,
        "chunks_pending": sorted(pending),
        "chunks_solved": sorted(result["chunk"] for result in solved),
        "chunks_failed": sorted(failed),
        "scenarios_solved": int(sum(result["scenarios"] for result in solved)),
        "counts": store.counts(),
        "solve_time": store.solve_time_summary(),
        "task_wall_time": float(sum(result["wall_time"] for result in solved)),
        "timings": timings,
    }


@flow(
    name="generate",
    description="Solve a campaign of OCPs into a chunked zarr store on Dask, one Dask task per chunk; resumes.",
    validate_parameters=True,
)
def generate(config: GenerateConfig) -> dict[str, Any]:
    """Solve every pending chunk of ``config``'s campaign into its store; returns a summary."""
    started = time.perf_counter()
    logger = get_run_logger()
    # Options the solvers refuse would fail every scenario on every retry: asked now.
    campaign = config.campaign
    check_solver_options(campaign.nlp_solver, campaign.ipopt_options, campaign.fatrop_options)
    if config.cluster is not None:  # Slurm that cannot take a job is refused before the lease and the store
        from flows.slurm import require_slurm

        require_slurm(config.cluster)
    label_this_run()
    lease, taken_here = _take_lease(config)
    resumes = (lease.previous or {}).get("run")
    if resumes:
        link_resumed(resumes)
        logger.info("resumes flow run %s, whose process died holding the store's lease", resumes)
    startup: ClusterStartup | None = None
    solved: list[dict] = []
    failed: list[int] = []
    timings: dict[str, Any] = {}
    try:
        store, pending, startup = _open_and_plan(config)
        timings["planned"] = time.perf_counter() - started
        logger.info(
            "store %s: %d chunks of %d scenarios, %d pending; cluster %s",
            store.url,
            store.n_chunks,
            store.chunk_size,
            len(pending),
            config.cluster_description,
        )
        _notify("planned", {"pending": sorted(pending), "n_chunks": store.n_chunks, "store": store.url})
        if pending:
            assert startup is not None  # _open_and_plan starts one whenever there is work
            solved, failed, solve_timings = _solve_pending(config, store, pending, startup, lease, started)
            timings.update(solve_timings)
    finally:
        if startup is not None:
            startup.close()
        if taken_here:
            lease.release()
    timings["cluster_closed"] = time.perf_counter() - started
    summary = _summary(config, store, pending, (solved, failed), resumes, timings)
    summary["wall_time"] = time.perf_counter() - started
    create_markdown_artifact(
        markdown=_summary_markdown(summary),
        key=SUMMARY_KEY,
        description=f"Result of the generate run on {store.url}",
    )
    if failed:
        raise RuntimeError(
            f"chunks {sorted(failed)} of {store.url} failed after retries; the other chunks "
            "are written. Re-run the same config to resume."
        )
    logger.info("done: %s", summary["counts"])
    return summary


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(generate(GenerateConfig.model_validate_json(sys.argv[1])), indent=2))
