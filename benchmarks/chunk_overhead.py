"""The generate flow's overhead per chunk: one scenario per chunk against chunks.

    .venv/bin/python benchmarks/chunk_overhead.py --n-scenarios 48 --workers 2

Runs the same campaign of the small plant (van der Pol, solves of ~10 ms) through the
generate flow twice in this process, on one temporary Prefect server (or the one
``PREFECT_API_URL`` names): once with one scenario per chunk, once with chunks of
``--chunk-size``; prints both wall times, their ratio and the implied overhead per
chunk and worker: its Dask task, the store's region writes and the progress artifact
(a chunk is no longer a Prefect task run: ``benchmarks/orchestration.py`` compares the
two dispatches).  The stores are identical (checked).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "error")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n-scenarios", type=int, default=48)
    parser.add_argument("--chunk-size", type=int, default=8)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--smoke", action="store_true", help="6 scenarios, chunks of 3: keeps this runnable")
    args = parser.parse_args()
    if args.smoke:
        args.n_scenarios, args.chunk_size = 6, 3

    import contextlib

    import numpy as np
    import xarray as xr
    from prefect.settings import PREFECT_API_URL
    from prefect.testing.utilities import prefect_test_harness

    from flows.config import GenerateConfig
    from flows.generate import generate

    server = contextlib.nullcontext() if PREFECT_API_URL.value() else prefect_test_harness(server_startup_timeout=120)
    with server, tempfile.TemporaryDirectory() as root:
        # Untimed: the process's first LocalCluster also starts the forkserver its workers
        # fork from; both timed runs then start their cluster the same way.
        generate(
            GenerateConfig(
                model="van_der_pol",
                n_scenarios=2,
                seed=0,
                store=f"{root}/warm.zarr",
                chunk_size=2,
                workers=args.workers,
            )
        )
        walls, sums = {}, {}
        for chunk in (1, args.chunk_size):
            config = GenerateConfig(
                model="van_der_pol",
                n_scenarios=args.n_scenarios,
                seed=0,
                store=f"{root}/c{chunk}.zarr",
                chunk_size=chunk,
                workers=args.workers,
            )
            started = time.perf_counter()
            summary = generate(config)
            walls[chunk] = time.perf_counter() - started
            sums[chunk] = summary["solve_time"]["sum"]
        a, b = (xr.open_zarr(f"{root}/c{c}.zarr") for c in (1, args.chunk_size))
        assert np.array_equal(a["u"].values, b["u"].values, equal_nan=True)
    tasks_1, tasks_c = args.n_scenarios, -(-args.n_scenarios // args.chunk_size)
    per_task = (walls[1] - walls[args.chunk_size]) / (tasks_1 - tasks_c) * args.workers
    print(
        f"{args.n_scenarios} scenarios on {args.workers} workers (sum of solve times "
        f"{sums[1]:.2f} s / {sums[args.chunk_size]:.2f} s)"
    )
    print(f"one scenario per chunk: {walls[1]:.2f} s wall ({tasks_1} chunks)")
    print(f"chunks of {args.chunk_size}:         {walls[args.chunk_size]:.2f} s wall ({tasks_c} chunks)")
    print(f"ratio {walls[1] / walls[args.chunk_size]:.2f}x; overhead about {per_task:.3f} s per chunk per worker")


if __name__ == "__main__":
    main()
