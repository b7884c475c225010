"""Dask workers as Slurm jobs: dask-jobqueue's SLURMCluster built from a config's
``cluster`` section (flows.config.SlurmOptions); docs/operations.md has the recipe."""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator

from flows.config import SlurmOptions

CLUSTER_CLASS = "dask_jobqueue.SLURMCluster"


class SlurmUnavailable(RuntimeError):
    """Slurm's commands or dask-jobqueue are missing here."""


def require_slurm() -> None:
    """Refuse early, in one line, where Slurm's commands or dask-jobqueue are missing."""
    missing = [program for program in ("sbatch", "squeue", "scancel") if shutil.which(program) is None]
    if missing:
        raise SlurmUnavailable(
            f"cluster: slurm needs Slurm's {', '.join(missing)} on PATH (run on a login node of the cluster)"
        )
    try:
        import dask_jobqueue  # noqa: F401 - only whether it is there
    except ImportError:
        raise SlurmUnavailable("cluster: slurm needs dask-jobqueue (pip install dask-jobqueue)") from None


def cluster_kwargs(options: SlurmOptions) -> dict:
    """SLURMCluster's arguments: ``cores`` single-threaded worker processes per job."""
    worker_args = []
    if options.worker_lifetime:
        # Staggered so that the jobs of one run do not all leave at once.
        worker_args += ["--lifetime", options.worker_lifetime, "--lifetime-stagger", "2m"]
    scheduler = {"dashboard_address": "127.0.0.1:0"}  # the dashboard: this machine only
    if options.scheduler_host:
        scheduler["host"] = options.scheduler_host
    kwargs = {
        "cores": options.cores,
        "processes": options.cores,  # one thread per worker: IPOPT/MUMPS is not thread-safe
        "memory": options.memory,
        "walltime": options.walltime,
        "queue": options.partition,
        "account": options.account,
        "job_extra_directives": list(options.job_directives),
        "worker_extra_args": worker_args,
        "scheduler_options": scheduler,
        "log_directory": options.log_directory,
    }
    if options.python:
        kwargs["python"] = options.python
    return kwargs


def adapt_kwargs(options: SlurmOptions) -> dict:
    """Keep ``jobs`` jobs: one that ends is replaced (Dask's adaptive deployment)."""
    return {"minimum_jobs": options.jobs, "maximum_jobs": options.jobs}


@contextlib.contextmanager
def slurm_cluster(options: SlurmOptions) -> Iterator[str]:
    """A SLURMCluster for the block, its jobs kept at ``options.jobs``; yields the
    scheduler's address."""
    require_slurm()
    from dask_jobqueue import SLURMCluster

    with SLURMCluster(**cluster_kwargs(options)) as cluster:
        cluster.adapt(**adapt_kwargs(options))
        yield cluster.scheduler_address
