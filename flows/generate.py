"""The generate flow: fan a campaign's pending chunks out to Dask, one Prefect task each.

``generate(config)`` opens or creates the store (a store made for another campaign is
refused before anything is written), plans the chunks that still hold a pending
scenario, and submits one :func:`tasks.prefect_tasks.solve_chunk_task` per pending
chunk through prefect-dask's :class:`~prefect_dask.DaskTaskRunner`: a temporary
``LocalCluster`` (``workers`` processes, one thread each: IPOPT/MUMPS is not
thread-safe) or the scheduler at ``config.dask_address``.

The task runner is built from the flow's own parameter, inside the flow, so a run
launched from the Prefect UI or a deployment honours ``dask_address`` and ``workers``
exactly like a call from Python or the CLI.

Re-running on the same store resumes: a chunk is done once its ``status`` (written
last) is, so only the chunks left pending are solved again.  A progress artifact
follows the chunks as they finish; a markdown artifact sums the run up at the end.

Run as a script (it starts a LocalCluster, hence the ``__main__`` guard)::

    python -m flows.generate '{"model": "van_der_pol", "n_scenarios": 24, "store": "runs/v.zarr"}'
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")

import numpy as np  # noqa: E402
import zarr  # noqa: E402
from prefect import flow, get_run_logger  # noqa: E402
from prefect.artifacts import (  # noqa: E402
    create_markdown_artifact,
    create_progress_artifact,
    update_progress_artifact,
)
from prefect.context import FlowRunContext  # noqa: E402
from prefect.futures import as_completed  # noqa: E402
from prefect.settings import PREFECT_API_URL, temporary_settings  # noqa: E402
from prefect_dask import DaskTaskRunner  # noqa: E402

from flows.config import ClusterOptions, GenerateConfig  # noqa: E402
from storage import schema  # noqa: E402
from storage.store import TrajectoryStore  # noqa: E402
from tasks.prefect_tasks import solve_chunk_task  # noqa: E402

PROGRESS_KEY = "generate-progress"
SUMMARY_KEY = "generate-summary"
QUANTILES = (0.0, 0.1, 0.5, 0.9, 0.99, 1.0)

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


def task_runner_for(config: ClusterOptions) -> DaskTaskRunner:
    """The Dask task runner ``config`` asks for: its scheduler, or a temporary LocalCluster."""
    if config.dask_address:
        return DaskTaskRunner(address=config.dask_address)
    return DaskTaskRunner(
        cluster_class="distributed.LocalCluster",
        cluster_kwargs={
            "n_workers": config.n_workers,
            "threads_per_worker": 1,  # IPOPT/MUMPS is not thread-safe
            "processes": True,
            "dashboard_address": ":0",  # never collide with another run's dashboard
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


def solve_time_quantiles(store: TrajectoryStore) -> dict[str, float]:
    """Quantiles, mean and sum of the wall seconds of every attempted scenario."""
    group = zarr.open_group(store.url, mode="r", storage_options=store.storage_options)
    status = np.asarray(group["status"][:])
    times = np.asarray(group["solve_time"][:])[status != schema.PENDING]
    times = times[np.isfinite(times)]
    if times.size == 0:
        return {}
    result = {f"q{round(q * 100):02d}": float(np.quantile(times, q)) for q in QUANTILES}
    result.update(mean=float(times.mean()), sum=float(times.sum()), n=int(times.size))
    return result


def _summary_markdown(summary: dict) -> str:
    counts = summary["counts"]
    lines = [
        f"# Campaign `{summary['model']}` — {summary['n_scenarios']} scenarios",
        "",
        f"Store: `{summary['store']}`  ",
        f"Chunks: {summary['n_chunks']} of {summary['chunk_size']} scenarios; "
        f"{len(summary['chunks_solved'])} solved in this run, "
        f"{len(summary['chunks_failed'])} failed, "
        f"{summary['n_chunks'] - len(summary['chunks_pending'])} were already done.  ",
        f"Cluster: {summary['cluster']}; wall time {summary['wall_time']:.2f} s",
        "",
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
            *[
                f"| {name} | {value:.4g} |"
                for name, value in quantiles.items()
                if name != "n"
            ],
            "",
            f"Solve times over {quantiles['n']} attempted scenarios.",
        ]
    lines += ["", "Open it with `xarray.open_zarr(" + repr(summary["store"]) + ")`."]
    return "\n".join(lines)


@flow(
    name="generate",
    description="Solve a campaign of OCPs into a chunked zarr store, one Dask task per chunk; resumes.",
    validate_parameters=True,
)
def generate(config: GenerateConfig) -> dict[str, Any]:
    """Solve every pending chunk of ``config``'s campaign into its store; returns a summary."""
    started = time.perf_counter()
    logger = get_run_logger()
    store = TrajectoryStore.open_or_create(
        config.store, config.campaign, config.chunk_size, config.storage_options
    )
    pending = store.pending_chunks()
    n_chunks = store.n_chunks
    cluster = config.dask_address or f"LocalCluster({config.n_workers} workers x 1 thread)"
    logger.info(
        "store %s: %d chunks of %d scenarios, %d pending; cluster %s",
        store.url, n_chunks, store.chunk_size, len(pending), cluster,
    )
    _notify("planned", {"pending": list(pending), "n_chunks": n_chunks, "store": store.url})

    done = n_chunks - len(pending)
    progress_id = create_progress_artifact(
        progress=100.0 * done / n_chunks,
        key=PROGRESS_KEY,
        description=f"Chunks of {store.url} written ({done} of {n_chunks} at start).",
    )

    solved: list[dict] = []
    failed: list[int] = []
    if pending:
        with task_runner_for(config) as runner, workers_report_here():
            futures = {}
            for chunk in pending:
                future = runner.submit(
                    solve_chunk_task,
                    parameters={
                        "store_url": store.url,
                        "chunk_index": chunk,
                        "storage_options": config.storage_options,
                    },
                )
                futures[future] = chunk
            for future in as_completed(list(futures)):
                chunk = futures[future]
                future.wait()  # sets the final state from the worker's answer
                state = future.state
                if state.is_completed():
                    result = future.result()
                    solved.append(result)
                    _notify("chunk", {**result, "ok": True})
                else:
                    failed.append(chunk)
                    logger.error("chunk %d failed after retries: %s", chunk, state.message)
                    _notify("chunk", {"chunk": chunk, "ok": False, "message": state.message})
                done += 1
                update_progress_artifact(
                    artifact_id=progress_id,
                    progress=100.0 * done / n_chunks,
                    description=(
                        f"Chunks of {store.url} finished: {done} of {n_chunks} "
                        f"({len(failed)} failed)."
                    ),
                )

    summary = {
        "store": store.url,
        "model": store.spec.model,
        "n_scenarios": store.n_scenarios,
        "chunk_size": store.chunk_size,
        "n_chunks": n_chunks,
        "cluster": cluster,
        "chunks_pending": list(pending),
        "chunks_solved": sorted(result["chunk"] for result in solved),
        "chunks_failed": sorted(failed),
        "scenarios_solved": int(sum(result["scenarios"] for result in solved)),
        "counts": store.counts(),
        "solve_time": solve_time_quantiles(store),
        "task_wall_time": float(sum(result["wall_time"] for result in solved)),
        "wall_time": time.perf_counter() - started,
    }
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
