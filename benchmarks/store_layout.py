"""The store's own costs against the number of scenarios, this checkout against another.

    .venv/bin/python benchmarks/store_layout.py --sizes 10000,100000 --chunk-size 10 \
        --baseline-checkout /work/main

For each size, in a fresh process per checkout (baseline first, then this one): create a
van der Pol store (horizon 5) with ``TrajectoryStore.create``, count its files, plan the
pending chunks (``pending_chunks``), count by status as ``mpc-factory info`` does
(``counts``, on a fresh handle), and open it with plain ``xr.open_zarr``.  With
``--fill`` every chunk is then written with synthetic results (zeros, status solved)
through ``write_chunk`` (with the plan drawn before the clock starts where the results
carry it, as a solve's do) and plan, info, open and files are measured again on the full
store.  Times are wall seconds of one run each, on whatever else the machine runs.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MEASURE = r"""
import json, os, sys, time
import numpy as np
import xarray as xr
from optimal_control.campaign import CampaignSpec
from storage.store import ChunkResults, TrajectoryStore

url, n, chunk, fill = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1"

def files():
    return sum(len(names) for _, _, names in os.walk(url))

def timed(call):
    started = time.perf_counter()
    value = call()
    return time.perf_counter() - started, value

def reads(prefix, out):
    out[prefix + "plan_s"], pending = timed(lambda: TrajectoryStore(url).pending_chunks())
    out[prefix + "info_s"], counts = timed(lambda: TrajectoryStore(url).counts())
    out[prefix + "open_zarr_s"], _ = timed(lambda: xr.open_zarr(url))
    out[prefix + "files"], out[prefix + "pending_chunks"], out[prefix + "counts"] = files(), len(pending), counts

out = {}
spec = CampaignSpec(model="van_der_pol", n_scenarios=n, seed=0, horizon=5)
out["create_s"], store = timed(lambda: TrajectoryStore.create(url, spec, chunk_size=chunk))
reads("", out)
if fill:
    # Where ChunkResults carries the solver's draws, they are drawn before the clock starts:
    # a solve draws them anyway, and the baseline drew them inside create_s.
    plan = hasattr(ChunkResults, "__dataclass_fields__") and "draws" in ChunkResults.__dataclass_fields__
    draws = [store.scenario_draws(*store.chunk_bounds(i)) if plan else None for i in range(store.n_chunks)]
    def write_all():
        for index in range(store.n_chunks):
            start, stop = store.chunk_bounds(index)
            k = stop - start
            z = np.zeros
            extra = {"draws": draws[index]} if plan else {}
            store.write_chunk(index, ChunkResults(
                x=z((k, 6, 2)), u=z((k, 5, 1)), y=z((k, 6, 1)), cost=z(k), status=np.ones(k, "i1"),
                iterations=z(k, "i4"), solve_time=z(k), attempts=np.ones(k, "i1"), ipopt_status=z(k, "i1"),
                start=z(k, "i1"), start_cost_spread=z(k), **extra))
    out["fill_s"], _ = timed(write_all)
    reads("full_", out)
print(json.dumps(out))
"""


def measure(checkout: Path, n: int, chunk: int, fill: bool) -> dict:
    python = checkout / ".venv" / "bin" / "python"
    with tempfile.TemporaryDirectory(prefix="store-layout-") as root:
        url = os.path.join(root, "store.zarr")
        done = subprocess.run(
            [
                str(python if python.exists() else sys.executable),
                "-c",
                MEASURE,
                url,
                str(n),
                str(chunk),
                str(int(fill)),
            ],
            cwd=checkout,
            env={**os.environ, "PYTHONPATH": str(checkout)},
            capture_output=True,
            text=True,
            check=False,
        )
        shutil.rmtree(url, ignore_errors=True)
    if done.returncode != 0:
        raise SystemExit(f"{checkout}: n={n} failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


COLUMNS = ("create_s", "files", "plan_s", "info_s", "open_zarr_s", "fill_s", "full_files", "full_plan_s", "full_info_s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="10000,100000", help="comma-separated numbers of scenarios")
    parser.add_argument("--chunk-size", type=int, default=10)
    parser.add_argument("--baseline-checkout", type=Path, help="another checkout (e.g. main) measured the same way")
    parser.add_argument("--baseline-sizes", help="sizes for the baseline (default: --sizes)")
    parser.add_argument("--fill", action="store_true", help="also write every chunk and measure the full store")
    parser.add_argument("--smoke", action="store_true", help="100 scenarios, chunks of 10, filled: keeps this runnable")
    args = parser.parse_args()
    if args.smoke:
        args.sizes, args.chunk_size, args.fill = "100", 10, True
    here = Path(__file__).resolve().parents[1]
    sizes = [int(value) for value in args.sizes.split(",")]
    baseline_sizes = set(int(v) for v in (args.baseline_sizes or args.sizes).split(","))
    print(f"chunk size {args.chunk_size}; wall seconds of one run; load {os.getloadavg()[0]:.1f}")
    print("checkout".ljust(12), "n".rjust(9), *(name.rjust(12) for name in COLUMNS))
    for n in sizes:
        runs = [("baseline", args.baseline_checkout)] if args.baseline_checkout and n in baseline_sizes else []
        measured = {}
        for label, checkout in [*runs, ("this", here)]:
            result = measured[label] = measure(checkout, n, args.chunk_size, args.fill)
            cells = [result.get(name, "") for name in COLUMNS]
            shown = [f"{c:.3f}" if isinstance(c, float) else str(c) for c in cells]
            print(label.ljust(12), str(n).rjust(9), *(cell.rjust(12) for cell in shown), flush=True)
            if args.smoke:
                print(json.dumps(result))
        if "baseline" in measured and args.fill:
            this, baseline = measured["this"]["fill_s"], measured["baseline"]["fill_s"]
            ratio = this / baseline
            print(f"n = {n}: writing every chunk, this / baseline = {ratio:.3f} ({this:.2f} s / {baseline:.2f} s)")


if __name__ == "__main__":
    started = time.perf_counter()
    main()
    print(f"total {time.perf_counter() - started:.1f} s")
