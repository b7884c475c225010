"""A task on the Dask task runner reads a store in its own thread, never through the cluster.

Inside a Prefect task on Dask, ``Dataset.load()`` hands the read to the cluster (Prefect
makes the worker's client the default), and its pieces wait for a worker thread: behind
the other workers' long tasks.  A paper-scale baselines run on two workers did every
chunk on one worker that way, the other sitting in ``load``.
"""

import distributed
from prefect import flow, task

from flows.config import ClusterOptions
from flows.generate import task_runner_for, workers_report_here
from storage.store import TrajectoryStore
from tasks.sweeping import _loaded_at


def _prefixes(dask_scheduler) -> list[str]:
    return sorted(dask_scheduler.task_prefixes)


@task
def read_on_a_worker(url: str) -> dict:
    loaded = {
        "sweep cell": int(_loaded_at(url, "worker-reads")["cost"].size),
        "store": int(TrajectoryStore(url).load()["cost"].size),
    }
    return {"sizes": loaded, "prefixes": distributed.get_client().run_on_scheduler(_prefixes)}


@flow
def reads(url: str) -> dict:
    with task_runner_for(ClusterOptions(workers=2)) as runner, workers_report_here():
        return runner.submit(read_on_a_worker, parameters={"url": url}).result()


def test_a_dask_task_reads_a_store_without_the_cluster(prefect_server, validation_stores):
    result = reads(validation_stores["ideal"])
    assert result["sizes"] == {"sweep cell": 8, "store": 8}
    assert not [prefix for prefix in result["prefixes"] if "open_dataset" in prefix], result["prefixes"]
