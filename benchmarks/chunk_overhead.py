"""Prefect-through-Dask overhead per task: one scenario per task against chunks.

    .venv/bin/python benchmarks/chunk_overhead.py --n-scenarios 48 --workers 2

Runs the same campaign of the small plant (van der Pol, solves of ~10 ms) through the
generate flow twice in this process, on one temporary Prefect server: once with one
scenario per task, once with chunks of ``--chunk-size``; prints both wall times, their
ratio and the implied overhead per task.  The stores are identical (checked).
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
    args = parser.parse_args()

    import numpy as np
    import xarray as xr
    from prefect.testing.utilities import prefect_test_harness

    from flows.config import GenerateConfig
    from flows.generate import generate

    with prefect_test_harness(server_startup_timeout=60), tempfile.TemporaryDirectory() as root:
        walls, sums = {}, {}
        for chunk in (1, args.chunk_size):
            config = GenerateConfig(model="van_der_pol", n_scenarios=args.n_scenarios, seed=0,
                                    store=f"{root}/c{chunk}.zarr", chunk_size=chunk, workers=args.workers)
            started = time.perf_counter()
            summary = generate(config)
            walls[chunk] = time.perf_counter() - started
            sums[chunk] = summary["solve_time"]["sum"]
        a, b = (xr.open_zarr(f"{root}/c{c}.zarr") for c in (1, args.chunk_size))
        assert np.array_equal(a["u"].values, b["u"].values, equal_nan=True)
    tasks_1, tasks_c = args.n_scenarios, -(-args.n_scenarios // args.chunk_size)
    per_task = (walls[1] - walls[args.chunk_size]) / (tasks_1 - tasks_c) * args.workers
    print(f"{args.n_scenarios} scenarios on {args.workers} workers (sum of solve times "
          f"{sums[1]:.2f} s / {sums[args.chunk_size]:.2f} s)")
    print(f"one scenario per task: {walls[1]:.2f} s wall ({tasks_1} tasks)")
    print(f"chunks of {args.chunk_size}:        {walls[args.chunk_size]:.2f} s wall ({tasks_c} tasks)")
    print(f"ratio {walls[1] / walls[args.chunk_size]:.2f}x; overhead about {per_task:.3f} s per task per worker")


if __name__ == "__main__":
    main()
