"""The generate flow's single parameter: a campaign plus how to execute it.

:class:`GenerateConfig` *is* a :class:`~optimal_control.campaign.CampaignSpec` (it inherits
every content field, its defaults, descriptions and model checks) with the execution
fields added: where the store lives, how it is chunked, and which Dask cluster solves
it.  One flat pydantic model gives the Prefect UI one flat form; :attr:`campaign`
gives back the pure content, which is what the store records and compares on resume.
"""

from __future__ import annotations

import os
import re
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from flows.forms import engineer_form
from optimal_control.campaign import CampaignSpec

EXECUTION_FIELDS = ("store", "chunk_size", "workers", "dask_address", "cluster", "storage_options")


def _generate_form(schema: dict[str, Any]) -> None:
    # Fields with a default_factory show no default in JSON schema; write their values so
    # the Prefect form shows every default.
    for name, field in CampaignSpec.model_fields.items():
        if field.default_factory is not None and name in schema["properties"]:
            schema["properties"][name].setdefault("default", field.default_factory())
    engineer_form(schema)


def available_cores() -> int:
    """CPU cores this process may run on (affinity-aware, at least 1)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


_WALLTIME = re.compile(r"^(\d+-)?\d+(:\d{2}){0,2}$")


class SlurmOptions(BaseModel):
    """Dask workers as Slurm batch jobs (dask-jobqueue's SLURMCluster, see docs/operations.md).

    The flow's process runs the Dask scheduler; each job runs ``cores`` worker processes of
    one thread each (IPOPT/MUMPS is not thread-safe).  ``jobs`` jobs are kept: a job that
    ends (``scancel``, pre-emption, its walltime) is a worker lost, its chunk runs again
    on another worker, and a new job is submitted in its place.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra=engineer_form)

    kind: Literal["slurm"] = Field("slurm", description="The cluster kind: slurm.")
    jobs: Annotated[int, Field(ge=1, le=10_000)] = Field(2, description="Slurm jobs kept running for the run.")
    cores: Annotated[int, Field(ge=1, le=1024)] = Field(
        1, description="Cores per job: one single-threaded Dask worker process per core."
    )
    memory: str = Field("2GiB", description="Memory per job (Dask's notation: 2GiB, 500MB).")
    walltime: str = Field("01:00:00", description="Walltime per job (Slurm's notation: [D-]HH:MM:SS, MM).")
    partition: str | None = Field(None, description="Slurm partition (sbatch -p); empty: the default.")
    account: str | None = Field(None, description="Slurm account (sbatch -A); empty: the user's default.")
    job_directives: list[str] = Field(
        [], description="More sbatch options, one per entry (e.g. --qos=normal, --constraint=intel)."
    )
    scheduler_host: str | None = Field(
        None,
        description="Address the jobs reach this machine's Dask scheduler on, and the only one it listens "
        "on; empty: this machine's address towards slurmctld. 127.0.0.1 only when the jobs run on this machine.",
    )
    interface: str | None = Field(
        None,
        description="Network interface (e.g. ib0) the Dask scheduler and workers listen on; empty: the "
        "scheduler listens on scheduler_host only, each worker on its own address towards the scheduler.",
    )
    start_timeout: Annotated[int, Field(ge=10, le=7 * 24 * 3600)] = Field(
        600,
        description="Seconds the run waits for its first job's worker (10 s to 7 days); past it the run "
        "stops, naming the jobs' Slurm state and reason (PENDING (Resources), ...).",
    )
    log_directory: str | None = Field(None, description="Directory of the jobs' stdout / stderr; empty: here.")
    certificate_directory: str | None = Field(
        None,
        description="Directory the jobs can read (a shared filesystem) where the run's temporary TLS key and "
        "certificate are written for the workers (mode 0600, removed at the end); empty: log_directory, "
        "else the working directory.",
    )
    python: str | None = Field(None, description="Python of the workers; empty: the one running the flow.")
    worker_lifetime: str | None = Field(
        None,
        description="A worker leaves on its own after this long (e.g. 55m), before its walltime, so its "
        "chunk moves on instead of being killed; empty: until the walltime.",
    )

    @field_validator("memory")
    @classmethod
    def _memory_shape(cls, value: str) -> str:
        from dask.utils import parse_bytes

        try:
            if parse_bytes(value) < 2**20:
                raise ValueError
        except ValueError:
            raise ValueError(f"must be an amount of at least 1MiB like 2GiB or 500MB, got {value!r}") from None
        return value

    @field_validator("walltime")
    @classmethod
    def _walltime_shape(cls, value: str) -> str:
        if not _WALLTIME.match(value.strip()):
            raise ValueError(f"must be Slurm's [D-]HH:MM:SS (or MM, MM:SS), got {value!r}")
        return value.strip()

    @property
    def description(self) -> str:
        return f"SLURMCluster({self.jobs} jobs x {self.cores} workers x 1 thread)"


class ClusterOptions(BaseModel):
    """Which Dask cluster runs a flow's tasks: a temporary LocalCluster or a scheduler."""

    # Every flow config derives from this: NaN and +-inf are refused in all of them.
    model_config = ConfigDict(allow_inf_nan=False, json_schema_extra=engineer_form)

    workers: Annotated[int, Field(ge=1, le=4096)] | None = Field(
        None,
        description=(
            "Worker processes of the temporary Dask LocalCluster (one thread each); "
            "empty: one per CPU core of the machine running the flow. "
            "Not used with a Dask address."
        ),
    )
    dask_address: str | None = Field(
        None,
        description=(
            "Address of an existing Dask scheduler, e.g. tcp://scheduler:8786; "
            "empty: start a temporary LocalCluster for this run."
        ),
    )

    cluster: SlurmOptions | None = Field(
        None,
        description="Dask workers as Slurm jobs (the section's fields, or just 'slurm'); empty or 'local': "
        "a temporary LocalCluster, or the scheduler at dask_address.",
    )

    @field_validator("cluster", mode="before")
    @classmethod
    def _cluster_kind(cls, value):
        if value == "local":
            return None
        if value == "slurm":
            return {"kind": "slurm"}
        return value

    @field_validator("dask_address")
    @classmethod
    def _address_shape(cls, value: str | None) -> str | None:
        if value is None or not value.strip():
            return None
        value = value.strip()
        rest = value.split("://", 1)[1] if "://" in value else value
        if not rest or any(ch.isspace() for ch in value):
            raise ValueError(f"must look like tcp://host:port, got {value!r}")
        return value

    @model_validator(mode="after")
    def _workers_need_local_cluster(self) -> ClusterOptions:
        if self.dask_address is not None and self.workers is not None:
            raise ValueError(
                "workers: sizes the temporary LocalCluster only; with dask_address "
                f"{self.dask_address!r} the cluster's own workers run the chunks, leave it empty"
            )
        if self.cluster is not None and self.dask_address is not None:
            raise ValueError(
                f"cluster: a Slurm cluster starts its own scheduler; with dask_address {self.dask_address!r} "
                "the chunks go to that one: give one of the two"
            )
        if self.cluster is not None and self.workers is not None:
            raise ValueError("workers: sizes the temporary LocalCluster only; with a Slurm cluster set cluster.jobs")
        return self

    @property
    def cluster_description(self) -> str:
        if self.cluster is not None:
            return self.cluster.description
        return self.dask_address or f"LocalCluster({self.n_workers} workers x 1 thread)"

    @property
    def n_workers(self) -> int:
        """The LocalCluster size this config asks for."""
        return self.workers if self.workers is not None else available_cores()


class GenerateConfig(ClusterOptions, CampaignSpec):
    """A campaign of deterministic OCP solves and where and how to run it."""

    model_config = ConfigDict(json_schema_extra=_generate_form)

    store: str = Field(
        "runs/campaign.zarr",
        min_length=1,
        description=(
            "Store path or fsspec URL (s3://bucket/key, ...); created if missing, "
            "resumed if it holds the same campaign, refused otherwise."
        ),
    )
    chunk_size: Annotated[int, Field(ge=1, le=1_000_000)] = Field(
        8,
        description=(
            "Scenarios per chunk: one Dask task and one shard of the store, the unit of retry and "
            "resume (the chunks all run under one Prefect task). Must match the store's when resuming."
        ),
    )
    storage_options: dict[str, Any] | None = Field(
        None, description="fsspec storage options for the store URL (credentials, endpoint...)."
    )

    @field_validator("store")
    @classmethod
    def _store_not_blank(cls, value: str) -> str:
        if not value.strip():
            raise ValueError("must be a path or an fsspec URL, got a blank string")
        return value.strip()

    @property
    def campaign(self) -> CampaignSpec:
        """The content of the campaign alone: what the store records."""
        return CampaignSpec(**self.model_dump(exclude=set(EXECUTION_FIELDS)))


def describe_chunks(n_scenarios: int, chunk_size: int) -> str:
    """``2 chunks (8 scenarios each, the last 4)`` for 12 scenarios in chunks of 8."""
    n_chunks = -(-n_scenarios // chunk_size)
    if n_chunks == 1:
        return f"1 chunk of {n_scenarios} scenarios"
    last = n_scenarios - (n_chunks - 1) * chunk_size
    each = f"{chunk_size} scenarios each" + (f", the last {last}" if last != chunk_size else "")
    return f"{n_chunks} chunks ({each})"
