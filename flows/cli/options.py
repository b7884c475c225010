"""The options several commands share, declared once: where a run's Dask workers come
from.  Their help is the config field's own description."""

from __future__ import annotations

from enum import StrEnum

import typer

from flows.deploy_settings import DASK_ADDRESS_ENV


def cluster_field_help(name: str, extra: str = "") -> str:
    from flows.config import ClusterOptions

    description = ClusterOptions.model_fields[name].description or ""
    return f"{description} {extra}".strip()


class ClusterKind(StrEnum):
    local = "local"
    slurm = "slurm"


WORKERS = typer.Option(help=cluster_field_help("workers"), show_default="one per CPU core")
DASK_ADDRESS = typer.Option(
    help=cluster_field_help("dask_address"), envvar=DASK_ADDRESS_ENV, show_default="none: a temporary LocalCluster"
)
CLUSTER = typer.Option(
    help="slurm: Dask workers as Slurm jobs (sized by the config's cluster section: jobs, cores, memory, "
    "walltime, partition, account; docs/operations.md); local: a temporary LocalCluster.",
    show_default="the config's, else local",
)

#: A plant of the user's own for the commands that read what exists (models, info, check).
OWN_PLANT = typer.Option(
    "--model",
    help="Your own plant, module:attr: imported because you name it (a store is data and never chooses code "
    "to run); registered plants need no flag.",
    show_default=False,
)


def load_own_plant(name: str | None):
    """The plant ``--model`` names (trusted: the user named it), or None without the flag."""
    if name is None:
        return None
    from plants.model import get_model, trust_model

    trust_model(name)
    return get_model(name)
