"""A task on the Dask task runner reads a store in its own thread, never through the cluster.

Inside a Prefect task on Dask, ``Dataset.load()`` hands the read to the cluster (Prefect
makes the worker's client the default), and its pieces wait for a worker thread: behind
the other workers' long tasks.  A paper-scale baselines run on two workers did every
chunk on one worker that way, the other sitting in ``load``.
"""

import distributed
import xarray as xr
from prefect import flow, task

from flows.config import ClusterOptions
from flows.generate import task_runner_for, workers_report_here
from storage.store import TrajectoryStore
from tasks.sweeping import _loaded_at


def _prefixes(dask_scheduler) -> list[str]:
    return sorted(dask_scheduler.task_prefixes)


@task
def read_on_a_worker(url: str) -> dict:
    """The project's two reads, then, as the control, a plain lazy load: the scheduler's
    task prefixes after each (a read through the cluster adds its graph's prefixes)."""
    client = distributed.get_client()
    before = client.run_on_scheduler(_prefixes)
    sizes = {
        "sweep cell": int(_loaded_at(url, "worker-reads")["cost"].size),
        "store": int(TrajectoryStore(url).load()["cost"].size),
    }
    after_ours = client.run_on_scheduler(_prefixes)
    xr.open_zarr(url, zarr_format=3)["cost"].load()
    after_plain = client.run_on_scheduler(_prefixes)
    return {"sizes": sizes, "before": before, "after ours": after_ours, "after plain": after_plain}


@flow
def reads(url: str) -> dict:
    with task_runner_for(ClusterOptions(workers=2)) as runner, workers_report_here():
        return runner.submit(read_on_a_worker, parameters={"url": url}).result()


def test_a_dask_task_reads_a_store_without_the_cluster(prefect_server, validation_stores):
    result = reads(validation_stores["ideal"])
    assert result["sizes"] == {"sweep cell": 8, "store": 8}
    assert result["after ours"] == result["before"], "the project's reads sent tasks to the cluster"
    # The control: the check sees a read that does go through the cluster.
    assert set(result["after plain"]) > set(result["after ours"]), result
