"""Orchestration efficiency of the generate flow: flow wall time against the solve time.

    .venv/bin/python benchmarks/orchestration.py --n-scenarios 200 --workers 2 --baseline
    .venv/bin/python benchmarks/orchestration.py --n-scenarios 200 --workers 1,2
    .venv/bin/python benchmarks/orchestration.py --n-scenarios 200 --chunk-size 4,8,16 --horizon 60

Runs campaigns through the real generate flow (a temporary Prefect server, or the one
``PREFECT_API_URL`` names; a temporary Dask LocalCluster of ``--workers`` processes),
each into a fresh store, and reads back the store's ``solve_time``.  For every run it
prints the flow's wall time (the ``generate(config)`` call, flow-run creation and
cluster start-up included), Σ solve_time / workers from that same store, and their
ratio: 1.0 would be an orchestration that costs nothing; issue 7 asks for ≤ 1.1.

``--baseline`` also runs, interleaved in the same process, the dispatch the flow used
before (one Prefect task per chunk through prefect-dask's task runner, no overlap of
cluster start-up with planning), defined below.  Several ``--workers`` give the
efficiency per worker (wall(1) / (k · wall(k))); several ``--chunk-size`` give the
chunk-size curve.  ``--horizon`` shortens the OCP, which makes solves faster: a
stand-in for a faster solver when measuring what the orchestration costs then.

The compiled NLP is built once in this process before anything is timed, so no run
pays a compiler; every worker still builds and loads it, as in production.  The last
line holds the ratio (of the first configuration; the baseline's beside it).
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import os
import statistics
import tempfile
import time

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "error")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")


def _baseline_flow():
    """The generate flow's dispatch as it was: one Prefect task run per chunk, submitted
    through the DaskTaskRunner; the cluster starts after the template is written."""
    from prefect import flow
    from prefect.artifacts import create_progress_artifact, update_progress_artifact
    from prefect.futures import as_completed

    from flows.generate import PROGRESS_KEY, task_runner_for, workers_report_here
    from storage.store import TrajectoryStore
    from tasks.prefect_tasks import solve_chunk_task

    @flow(name="generate-per-chunk-tasks", validate_parameters=False)
    def generate_per_chunk_tasks(config) -> dict:
        started = time.perf_counter()
        store = TrajectoryStore.open_or_create(config.store, config.campaign, config.chunk_size, config.storage_options)
        pending, n_chunks = store.pending_chunks(), store.n_chunks
        done = n_chunks - len(pending)
        progress_id = create_progress_artifact(progress=100.0 * done / n_chunks, key=PROGRESS_KEY)
        if pending:
            with task_runner_for(config) as runner, workers_report_here():
                futures = [
                    runner.submit(
                        solve_chunk_task,
                        parameters={
                            "store_url": store.url,
                            "chunk_index": chunk,
                            "storage_options": config.storage_options,
                        },
                    )
                    for chunk in pending
                ]
                for future in as_completed(futures):
                    future.wait()
                    future.result()
                    done += 1
                    update_progress_artifact(artifact_id=progress_id, progress=100.0 * done / n_chunks)
        return {"solve_time": store.solve_time_summary(), "wall_time": time.perf_counter() - started}

    return generate_per_chunk_tasks


def _run(flow_fn, config) -> dict:
    import numpy as np

    from storage.store import TrajectoryStore

    started = time.perf_counter()
    summary = flow_fn(config)
    wall = time.perf_counter() - started
    solve_times = np.asarray(TrajectoryStore(config.store).dataset()["solve_time"].values)
    assert np.isfinite(solve_times).all(), "a scenario was left unsolved"
    workers = config.n_workers
    ideal = float(solve_times.sum()) / workers
    return {
        "wall": wall,
        "flow_body": summary["wall_time"],
        "ideal": ideal,
        "ratio": wall / ideal,
        "median_solve": float(np.median(solve_times)),
        "timings": summary.get("timings", {}),
    }


def _arguments() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n-scenarios", type=int, default=200)
    parser.add_argument("--model", default="parallel_reactor")
    parser.add_argument("--horizon", type=int, default=None, help="OCP horizon (the model's if unset)")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--workers", default="2", help="comma-separated LocalCluster sizes")
    parser.add_argument("--chunk-size", default="8", help="comma-separated chunk sizes")
    parser.add_argument("--repeats", type=int, default=1, help="runs of each configuration, interleaved")
    parser.add_argument("--baseline", action="store_true", help="also run the per-chunk Prefect task dispatch")
    parser.add_argument("--smoke", action="store_true", help="a handful of small scenarios, to keep this runnable")
    args = parser.parse_args()
    if args.smoke:
        args.model, args.n_scenarios, args.horizon, args.chunk_size = "van_der_pol", 6, 20, "2"
        args.baseline, args.repeats = True, 1
    args.worker_counts = [int(value) for value in args.workers.split(",")]
    args.chunk_sizes = [int(value) for value in args.chunk_size.split(",")]
    return args


def _campaign(args: argparse.Namespace) -> dict:
    """The campaign of every run, its NLP built once here, untimed."""
    from flows.config import GenerateConfig
    from tasks.solving import prepare_solver

    campaign = dict(model=args.model, n_scenarios=args.n_scenarios, seed=args.seed)
    if args.horizon is not None:
        campaign["horizon"] = args.horizon
    built = prepare_solver(GenerateConfig(**campaign).campaign.to_json())
    print(
        f"NLP built (compiled or loaded from the cache) in {built:.1f} s, before any run; "
        f"load average {os.getloadavg()[0]:.2f}"
    )
    return campaign


def _run_line(variant: tuple, result: dict, first_cluster: bool) -> str:
    chunk, workers, path = variant
    timings = result["timings"]
    extra = ""
    if timings:
        extra = (
            f"  [planned {timings['planned']:.2f} s, cluster up {timings['cluster_ready']:.2f} s, "
            f"chunks done {timings['chunks_done']:.2f} s, "
            f"cluster closed {timings['cluster_closed']:.2f} s, "
            f"warm-up {max(timings.get('warmup') or [0]):.2f} s]"
        )
    if first_cluster:
        extra += "  (this process's first cluster: it started the forkserver)"
    return (
        f"{path:9s} chunk {chunk:3d} workers {workers}: wall {result['wall']:7.2f} s "
        f"(flow body {result['flow_body']:7.2f} s), sum(solve)/workers {result['ideal']:7.2f} s, "
        f"ratio {result['ratio']:.3f}, median solve {result['median_solve']:.3f} s, "
        f"load {os.getloadavg()[0]:.2f}{extra}"
    )


def _run_all(args: argparse.Namespace, campaign: dict, paths: dict) -> dict[tuple, list[dict]]:
    """Every (chunk size, workers, path) ``args.repeats`` times, interleaved, each into a
    fresh store: their results by variant."""
    from prefect.settings import PREFECT_API_URL
    from prefect.testing.utilities import prefect_test_harness

    from flows.config import GenerateConfig

    server = contextlib.nullcontext() if PREFECT_API_URL.value() else prefect_test_harness(server_startup_timeout=120)
    variants = list(itertools.product(args.chunk_sizes, args.worker_counts, paths))
    results: dict[tuple, list[dict]] = {variant: [] for variant in variants}
    forkserver_started = False
    with server, tempfile.TemporaryDirectory() as root:
        for repeat in range(args.repeats):
            # Rotate the order so that neither path always runs first (or on a cold disk cache).
            shift = repeat % len(variants)
            for index, variant in enumerate(variants[shift:] + variants[:shift]):
                chunk, workers, path = variant
                config = GenerateConfig(
                    **campaign, store=f"{root}/r{repeat}-{index}.zarr", chunk_size=chunk, workers=workers
                )
                result = _run(paths[path], config)
                results[variant].append(result)
                first_cluster = path == "candidate" and not forkserver_started
                forkserver_started = forkserver_started or path == "candidate"
                print(_run_line(variant, result, first_cluster), flush=True)
    return results


def _print_summary(args: argparse.Namespace, results: dict[tuple, list[dict]], paths: dict) -> None:
    def median(variant, key="ratio"):
        return statistics.median(result[key] for result in results[variant])

    print("medians over repeats:")
    for variant in results:
        print(
            f"  {variant[2]:9s} chunk {variant[0]:3d} workers {variant[1]}: ratio {median(variant):.3f}, "
            f"wall {median(variant, 'wall'):.2f} s"
        )
    if len(args.worker_counts) > 1:
        one = min(args.worker_counts)
        for chunk, path in itertools.product(args.chunk_sizes, paths):
            for workers in args.worker_counts:
                if workers != one:
                    speedup = median((chunk, one, path), "wall") / median((chunk, workers, path), "wall")
                    print(
                        f"  {path:9s} chunk {chunk:3d}: {one} -> {workers} workers speed-up {speedup:.2f}x, "
                        f"efficiency per worker {speedup * one / workers:.2f}"
                    )
    first = (args.chunk_sizes[0], args.worker_counts[0], "candidate")
    line = (
        f"ratio wall / (sum solve_time / workers), chunk {first[0]}, {first[1]} workers, "
        f"{args.n_scenarios} scenarios: {median(first):.3f}"
    )
    if args.baseline:
        base = first[:2] + ("baseline",)
        line += (
            f"; baseline {median(base):.3f}; baseline wall / candidate wall "
            f"{median(base, 'wall') / median(first, 'wall'):.2f}x"
        )
    print(line)


def main() -> None:
    args = _arguments()
    from flows.generate import generate

    campaign = _campaign(args)
    paths = {"candidate": generate}
    if args.baseline:
        paths["baseline"] = _baseline_flow()
    results = _run_all(args, campaign, paths)
    _print_summary(args, results, paths)


if __name__ == "__main__":
    main()
