"""Cost curves of the factory against the campaign's size n (issue 24): the capacity plan's inputs.

    .venv/bin/python benchmarks/scale.py --sizes 1000,10000,100000,1000000 --solve-up-to 100000 \
        --figure docs/figures/scale.png
    .venv/bin/python benchmarks/scale.py --smoke

For every n it prints, each with the command's own timer (``time.perf_counter``):

- ``create``: :meth:`TrajectoryStore.create` of an n-scenario store, and the files it holds;
- ``plan``: :meth:`TrajectoryStore.pending_chunks` of the new store;
- ``info``: what ``mpc-factory info`` reads (the handle, its counts);
- ``open_zarr``: ``xarray.open_zarr`` of the store;
- ``solve``: for n up to ``--solve-up-to``, the generate flow (a temporary Prefect server,
  a LocalCluster of ``--workers``) on ``ONE_STATE``, a one-state plant whose horizon-5 OCP
  solves in about a millisecond, so the factory's own cost is what shows: the overhead per
  scenario is (wall x workers - sum of the stored solve times) / n, and the client's
  memory is the flow process's peak RSS above its RSS before the run.  ``--baseline`` also
  runs the former dispatch (every chunk submitted at once, the store opened per chunk, the
  progress artifact updated per finished batch), interleaved;
- larger stores are filled with synthetic solved data (the solved trajectories of the
  first ``--solve-up-to`` scenarios, repeated: their values are not optima, their sizes and
  layout are a solved store's), written in large aligned regions;
- ``check``: :func:`storage.integrity.check_store` (8 scenarios re-simulated);
- ``derive``: :func:`storage.training.derive_training_set` of the whole store, and the
  block-wise :func:`storage.training.training_set_blocks` (``--block`` scenarios a block),
  each with its peak of traced memory (tracemalloc: numpy's buffers included);
- ``fit``: the paper's forest (:func:`learning.learners.fit_controller`, no split scores)
  on :func:`storage.training.derive_training_set_within` ``--max-samples``: at most that
  many samples, whole scenarios chosen by the stated rule.

The last lines are the table and, with ``--figure``, a log-log figure of seconds (and
memory) against n.  ``--smoke``: tiny sizes, no baseline, to keep the script runnable.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import tempfile
import threading
import time
import tracemalloc

import casadi as ca

from plants.labels import InputBins
from plants.model import PlantModel

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "error")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")

#: x' = -a x + u, y = x: one state, one input, one parameter; its horizon-5 OCP solves in
#: about a millisecond, so a campaign of it measures what the factory costs around a solve.
ONE_STATE = PlantModel(
    name="one_state",
    description="one stable state driven by a bounded input, a millisecond's solve (benchmarks/scale.py)",
    state_names=("x",),
    input_names=("u",),
    output_names=("y",),
    param_names=("a",),
    dynamics=lambda x, u, w: ca.vertcat(-w[0] * x[0] + u[0]),
    output=lambda x, u, w: x[0],
    stage_cost=lambda x_next, u, w: 0.1 * (x_next[0] ** 2 + 0.1 * u[0] ** 2),
    input_lower=(-1.0,),
    input_upper=(1.0,),
    x0_lower=(-1.0,),
    x0_upper=(1.0,),
    w_nominal=(1.0,),
    w_sigma=(0.1,),
    dt=0.1,
    horizon=5,
    substeps=1,
    input_bins=InputBins(thresholds=(-0.5, 0.5), values=(-1.0, 0.0, 1.0)),
)
#: Its name as a config gives it (this file is the module ``scale`` where it runs as a script).
MODEL = "scale:ONE_STATE"
M, m = 2, 3  # windows of the horizon-5 trajectories: 3 samples a scenario


def _arguments() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="1000,10000,100000", help="comma-separated n")
    parser.add_argument("--solve-up-to", type=int, default=100_000, help="largest n solved for real")
    parser.add_argument("--chunk-size", type=int, default=64)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--baseline", action="store_true", help="also run the former dispatch")
    parser.add_argument("--baseline-up-to", type=int, default=10_000, help="largest n the former dispatch runs")
    parser.add_argument("--block", type=int, default=10_000, help="scenarios per derivation block")
    parser.add_argument("--max-samples", type=int, default=100_000, help="samples the fit keeps at most")
    parser.add_argument("--figure", default=None, help="write the log-log figure (PNG) here")
    parser.add_argument(
        "--chunk-parts", default="", help="comma-separated chunk sizes: time a worker's steps of one chunk at each"
    )
    parser.add_argument("--smoke", action="store_true", help="tiny sizes: keeps the script runnable")
    args = parser.parse_args()
    if args.smoke:
        args.sizes, args.solve_up_to, args.chunk_size, args.block, args.max_samples = "40,200", 40, 8, 64, 300
        args.baseline, args.chunk_parts = True, "4"
    args.n = sorted(int(float(value)) for value in args.sizes.split(","))
    return args


def _files(path: str) -> int:
    return sum(len(names) for _, _, names in os.walk(path))


def _timed(function, *arguments, **keywords):
    started = time.perf_counter()
    result = function(*arguments, **keywords)
    return result, time.perf_counter() - started


def _traced(function, *arguments, **keywords):
    """(result, seconds, peak MB of memory traced while it ran)."""
    tracemalloc.start()
    try:
        result, seconds = _timed(function, *arguments, **keywords)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return result, seconds, peak / 1e6


class PeakRss:
    """This process's peak resident memory above its start, sampled every 20 ms."""

    def __enter__(self):
        import psutil

        self._process = psutil.Process()
        self.start = self.peak = self._process.memory_info().rss
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _sample(self) -> None:
        while not self._stop.wait(0.02):
            self.peak = max(self.peak, self._process.memory_info().rss)

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    @property
    def megabytes(self) -> float:
        return (self.peak - self.start) / 1e6


def _spec(n: int):
    from optimal_control.campaign import CampaignSpec

    return CampaignSpec(model=MODEL, n_scenarios=n, seed=0)


def store_costs(url: str, n: int, chunk_size: int) -> dict:
    """create, plan, info and open_zarr of a new n-scenario store."""
    import xarray as xr

    from storage.store import TrajectoryStore

    store, create = _timed(TrajectoryStore.create, url, _spec(n), chunk_size)
    files = _files(url)
    _, plan = _timed(store.pending_chunks)
    _, info = _timed(lambda: TrajectoryStore(url).counts())
    _, open_zarr = _timed(xr.open_zarr, url)
    return {"create": create, "files": files, "plan": plan, "info": info, "open_zarr": open_zarr}


def chunk_parts(root: str, chunk_size: int, chunks: int = 5) -> dict:
    """Milliseconds of each step of a chunk as a worker runs it (tasks.solving.solve_chunk's
    steps, one process, a fenced store): open the store, check the fence, solve, write."""
    import numpy as np

    from storage.lease import StoreLease
    from storage.store import TrajectoryStore
    from tasks.solving import prepare_solver, solve_scenarios

    url = f"{root}/parts-{chunk_size}.zarr"
    TrajectoryStore.create(url, _spec(chunks * chunk_size), chunk_size)
    prepare_solver(_spec(chunk_size).to_json())
    steps = {"open": 0.0, "fence": 0.0, "solve": 0.0, "write": 0.0, "solve_time": 0.0}
    with StoreLease(url) as lease:
        fence = lease.fence()
        for chunk in range(chunks):
            store, seconds = _timed(TrajectoryStore, url)
            steps["open"] += seconds
            steps["fence"] += _timed(fence.check)[1]
            results, seconds = _timed(solve_scenarios, store.spec, np.arange(*store.chunk_bounds(chunk)))
            steps["solve"] += seconds
            steps["solve_time"] += float(results.solve_time.sum())
            steps["write"] += _timed(store.write_chunk, chunk, results, fence)[1]
    return {name: 1e3 * value / chunks for name, value in steps.items()}


def _former_dispatch():
    """The generate flow's solving as it was before windowed submission: every chunk
    submitted at once, the store opened by every chunk, the progress artifact updated
    per finished batch."""
    import uuid

    from distributed import as_completed
    from prefect import flow
    from prefect.artifacts import create_progress_artifact, update_progress_artifact

    from flows.generate import PROGRESS_KEY, ClusterStartup, largest_first
    from storage.store import TrajectoryStore
    from tasks.solving import solve_chunk

    @flow(name="generate-former-dispatch", validate_parameters=False)
    def former_dispatch(config) -> dict:
        started = time.perf_counter()
        store = TrajectoryStore(config.store)
        pending = largest_first(store, store.pending_chunks())
        startup = ClusterStartup(config, store.spec.to_json())
        try:
            client = startup.client
            ready = time.perf_counter() - started
            artifact = create_progress_artifact(progress=0.0, key=PROGRESS_KEY)
            run = uuid.uuid4().hex[:8]
            futures = [
                client.submit(solve_chunk, store.url, chunk, key=f"former-{chunk}-{run}", pure=False)
                for chunk in pending
            ]
            done = 0
            for batch in as_completed(futures, loop=client.loop).batches():
                for future in batch:
                    future.result()
                done += len(batch)
                update_progress_artifact(artifact_id=artifact, progress=100.0 * done / len(pending))
            finished = time.perf_counter() - started
        finally:
            startup.close()
        return {"timings": {"cluster_ready": ready, "chunks_done": finished}}

    return former_dispatch


def _solve_sum(url: str) -> float:
    import numpy as np
    import zarr

    times = np.asarray(zarr.open_group(url, mode="r")["solve_time"][:])
    if not np.isfinite(times).all():
        raise RuntimeError(f"{url}: a scenario was left unsolved")
    return float(times.sum())


def generate_costs(flow_function, url: str, n: int, args: argparse.Namespace) -> dict:
    """One solving run of the created store ``url``: its wall time, the cluster's start,
    the overhead per scenario while chunks ran, the client's peak memory."""
    from flows.config import GenerateConfig

    config = GenerateConfig(
        model=MODEL, n_scenarios=n, seed=0, store=url, chunk_size=args.chunk_size, workers=args.workers
    )
    with PeakRss() as rss:
        summary, wall = _timed(flow_function, config)
    solve_sum = _solve_sum(url)
    timings = summary["timings"]
    solving = timings["chunks_done"] - timings["cluster_ready"]
    return {
        "wall": wall,
        "solve_sum": solve_sum,
        "start": timings["cluster_ready"],
        "overhead_ms": 1e3 * (solving * args.workers - solve_sum) / n,
        "overall_ms": 1e3 * (wall * args.workers - solve_sum) / n,
        "client_mb": rss.megabytes,
    }


# The plan (x0, w, w_redraws) is copied with the results: a sharded store writes it with a
# unit's results, not at creation, and the copied trajectories start at their source's x0.
FILLED = ("x0", "w", "w_redraws", "x", "u", "y", "cost", "status", "iterations", "solve_time", "attempts")
FILLED += ("ipopt_status", "start")


def fill_synthetic(url: str, source: str, block: int) -> float:
    """Fill every scenario of ``url`` with the solved results of ``source``, repeated, in
    aligned regions of ``block`` scenarios; the seconds it took (not a factory cost)."""
    import numpy as np
    import xarray as xr

    started = time.perf_counter()
    results = xr.open_zarr(source)[list(FILLED)].load()
    n_source = results.sizes["scenario"]
    n = xr.open_zarr(url).sizes["scenario"]
    for begin in range(0, n, block):
        end = min(begin + block, n)
        rows = np.arange(begin, end) % n_source
        part = results.isel(scenario=rows)
        part = part.drop_vars(list(part.coords))
        # data first, status last, as a chunk's writer does
        part.drop_vars("status").to_zarr(url, region={"scenario": slice(begin, end)}, zarr_format=3)
        part[["status"]].to_zarr(url, region={"scenario": slice(begin, end)}, zarr_format=3)
    return time.perf_counter() - started


def learning_costs(url: str, args: argparse.Namespace) -> dict:
    """check, the whole derivation, the block-wise one, and the fit within the budget."""
    import numpy as np
    import xarray as xr

    from learning.learners import fit_controller
    from storage.integrity import check_store
    from storage.training import derive_training_set, derive_training_set_within, training_set_blocks

    _, check = _timed(check_store, url)
    whole, derive, derive_mb = _traced(derive_training_set, xr.open_zarr(url), M, m)
    n_samples = len(whole)
    del whole

    def blockwise() -> int:
        return sum(len(part) for part in training_set_blocks(xr.open_zarr(url), M, m, scenarios_per_block=args.block))

    streamed, blocks, blocks_mb = _traced(blockwise)
    assert streamed == n_samples
    kept, within, within_mb = _traced(
        derive_training_set_within, xr.open_zarr(url), M, m, max_samples=args.max_samples, seed=0
    )
    _, fit = _timed(
        fit_controller,
        kept.features,
        kept.targets,
        kept.groups,
        M=M,
        input_lower=np.array(ONE_STATE.input_lower),
        input_upper=np.array(ONE_STATE.input_upper),
        bins=kept.bins,
        evaluate_splits=False,
    )
    return {
        "check": check,
        "samples": n_samples,
        "derive": derive,
        "derive_mb": derive_mb,
        "blocks": blocks,
        "blocks_mb": blocks_mb,
        "within": within,
        "within_mb": within_mb,
        "fit_samples": len(kept),
        "fit": fit,
    }


COLUMNS = (
    ("n", "{:>9d}"),
    ("create", "{:9.2f}"),
    ("files", "{:>8d}"),
    ("plan", "{:7.3f}"),
    ("info", "{:7.3f}"),
    ("open_zarr", "{:9.3f}"),
    ("overhead_ms", "{:11.3f}"),
    ("former_ms", "{:9.3f}"),
    ("client_mb", "{:9.1f}"),
    ("check", "{:7.2f}"),
    ("derive", "{:7.2f}"),
    ("derive_mb", "{:9.1f}"),
    ("blocks_mb", "{:9.1f}"),
    ("fit", "{:7.2f}"),
)


def _width(form: str) -> int:
    return len(form.format(0 if "d}" in form else 0.0))


def _row(result: dict) -> str:
    cells = [
        f"{'-':>{_width(form)}}" if result.get(name) is None else form.format(result[name]) for name, form in COLUMNS
    ]
    return " ".join(cells)


def measure(n: int, root: str, args: argparse.Namespace, flows: dict, solved: list[str]) -> dict:
    """Every cost of one size n (solving it when n <= --solve-up-to, else a synthetic fill)."""
    from storage.store import TrajectoryStore

    url = f"{root}/n{n}.zarr"
    result = {"n": n, **store_costs(url, n, args.chunk_size)}
    if n <= args.solve_up_to:
        if (
            "former" in flows and n <= args.baseline_up_to
        ):  # the baseline first on its own store, so neither always runs on a warm cache
            TrajectoryStore.create(f"{root}/former-n{n}.zarr", _spec(n), args.chunk_size)
            former = generate_costs(flows["former"], f"{root}/former-n{n}.zarr", n, args)
            result.update(former_ms=former["overhead_ms"], former=former)
        result.update(generate_costs(flows["candidate"], url, n, args))
        solved.append(url)
    else:
        result["fill"] = fill_synthetic(url, solved[-1], block=args.chunk_size * max(1, 100_000 // args.chunk_size))
    result.update(learning_costs(url, args))
    return result


def _detail(result: dict) -> str:
    line = f"n = {result['n']}: "
    if "wall" in result:
        line += (
            f"generate wall {result['wall']:.2f} s (cluster up {result['start']:.2f} s), sum of solve times "
            f"{result['solve_sum']:.2f} s, overhead {result['overhead_ms']:.3f} ms per scenario while chunks ran "
            f"({result['overall_ms']:.3f} ms counting the run's start), client +{result['client_mb']:.1f} MB"
        )
        if "former" in result:
            former = result["former"]
            line += (
                f"; former dispatch wall {former['wall']:.2f} s, overhead {former['overhead_ms']:.3f} ms "
                f"({former['overall_ms']:.3f}), client +{former['client_mb']:.1f} MB"
            )
    else:
        line += f"synthetic fill {result['fill']:.1f} s (not a factory cost)"
    return line + (
        f"; {result['samples']} samples, derive {result['derive']:.2f} s / {result['derive_mb']:.1f} MB whole, "
        f"{result['blocks']:.2f} s / {result['blocks_mb']:.1f} MB in blocks; within the budget "
        f"{result['within']:.2f} s / {result['within_mb']:.1f} MB; fit of {result['fit_samples']} samples "
        f"{result['fit']:.2f} s; load {os.getloadavg()[0]:.2f}"
    )


def figure(results: list[dict], path: str) -> None:
    """Seconds (and MB) against n, log-log."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 4.5), layout="constrained")
    seconds, memory = fig.subplots(1, 2)
    n = [result["n"] for result in results]
    for name in ("create", "plan", "info", "open_zarr", "check", "derive", "fit"):
        seconds.loglog(n, [max(result[name], 1e-4) for result in results], marker="o", label=name)
    solved = [result for result in results if "wall" in result]
    if solved:
        seconds.loglog(
            [r["n"] for r in solved], [r["overhead_ms"] * r["n"] / 1e3 for r in solved], marker="s", label="overhead"
        )
    seconds.set(xlabel="scenarios n", ylabel="seconds", title="cost against n")
    seconds.legend(fontsize="small")
    for name in ("derive_mb", "blocks_mb", "within_mb"):
        memory.loglog(n, [max(result[name], 1e-2) for result in results], marker="o", label=name)
    memory.set(xlabel="scenarios n", ylabel="MB (traced peak)", title="derivation memory against n")
    memory.legend(fontsize="small")
    fig.savefig(path, dpi=120)


def main() -> None:
    args = _arguments()
    from prefect.settings import PREFECT_API_URL
    from prefect.testing.utilities import prefect_test_harness

    from flows.generate import generate
    from plants.model import get_model, trust_model

    trust_model(MODEL)  # named here by the user, as --model would
    get_model(MODEL)  # imported once here: its directory is handed to the workers
    flows = {"candidate": generate}
    if args.baseline:
        flows["former"] = _former_dispatch()
    server = contextlib.nullcontext() if PREFECT_API_URL.value() else prefect_test_harness(server_startup_timeout=120)
    results: list[dict] = []
    solved: list[str] = []
    with server, tempfile.TemporaryDirectory() as root:
        # Untimed: the process's first cluster starts the forkserver the later ones fork from.
        generate_costs(generate, _warm_store(root, args), args.chunk_size, args)
        for size in [int(value) for value in args.chunk_parts.split(",") if value]:
            parts = chunk_parts(root, size)
            print(
                f"a chunk of {size}, ms: open the store {parts['open']:.2f}, fence check {parts['fence']:.2f}, "
                f"solve {parts['solve']:.2f} (of which the stored solve times {parts['solve_time']:.2f}), "
                f"write {parts['write']:.2f}; load {os.getloadavg()[0]:.2f}",
                flush=True,
            )
        for n in args.n:
            results.append(measure(n, root, args, flows, solved))
            print(_detail(results[-1]), flush=True)
    print(f"chunk size {args.chunk_size}, {args.workers} workers; seconds unless named")
    print(" ".join(f"{name:>{_width(form)}}" for name, form in COLUMNS))
    for result in results:
        print(_row(result))
    overheads = [result["overhead_ms"] for result in results if "overhead_ms" in result]
    if overheads:
        print(
            f"overhead per scenario while chunks ran: {statistics.median(overheads):.3f} ms median over the solved "
            f"sizes (min {min(overheads):.3f}, max {max(overheads):.3f})"
        )
    if args.figure:
        figure(results, args.figure)
        print(f"figure: {args.figure}")


def _warm_store(root: str, args: argparse.Namespace) -> str:
    from storage.store import TrajectoryStore

    url = f"{root}/warm.zarr"
    TrajectoryStore.create(url, _spec(args.chunk_size), args.chunk_size)
    return url


if __name__ == "__main__":
    main()
