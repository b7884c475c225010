"""Deployments of every flow, served by ``mpc-factory serve``.

``build_deployments`` gives the UI one deployment per flow (generate, sweep,
reproduce, aggregate) with defaults rooted at the store root, plus ``generate-nightly`` on a cron
schedule (default 02:00 UTC).  The Dask address, when set (compose sets it to the
scheduler service), goes into every default so runs fan out to that cluster.
"""

from __future__ import annotations

import os
import signal
from typing import Any

from prefect import serve
from prefect.deployments.runner import RunnerDeployment
from prefect.schedules import Cron

from flows.aggregate import AggregateConfig, aggregate
from flows.config import GenerateConfig
from flows.deploy_settings import DASK_ADDRESS_ENV, DEFAULT_NIGHTLY_CRON, DEFAULT_STORE_ROOT, STORE_ROOT_ENV
from flows.forms import parameters_for_form
from flows.generate import generate
from flows.nightly import generate_nightly
from flows.reproduce import ReproduceConfig, reproduce
from flows.sweep import sweep


def _join(root: str, name: str) -> str:
    return f"{root.rstrip('/')}/{name}"


def default_parameters(
    store_root: str, dask_address: str | None, workers: int | None = None
) -> dict[str, dict[str, Any]]:
    """Each deployment's default parameters (what the UI's form starts from)."""
    cluster = {"dask_address": dask_address} if dask_address else {"workers": workers}
    cluster = {key: value for key, value in cluster.items() if value is not None}
    return {
        "generate": {
            "config": parameters_for_form(GenerateConfig(store=_join(store_root, "campaign.zarr"), **cluster))
        },
        "generate-nightly": {
            "config": parameters_for_form(
                GenerateConfig(store=_join(store_root, "nightly/{date}.zarr"), n_scenarios=200, **cluster)
            )
        },
        "sweep": {
            "config": {
                "train_store": _join(store_root, "reproduce/stores/train.zarr"),
                "ideal_store": _join(store_root, "reproduce/stores/ideal.zarr"),
                "nominal_store": _join(store_root, "reproduce/stores/nominal.zarr"),
                "results": _join(store_root, "sweep"),
                **cluster,
            }
        },
        "reproduce": {"config": parameters_for_form(ReproduceConfig(out=_join(store_root, "reproduce"), **cluster))},
        "aggregate": {
            "config": parameters_for_form(
                AggregateConfig(
                    train_store=_join(store_root, "reproduce/stores/train.zarr"),
                    ideal_store=_join(store_root, "reproduce/stores/ideal.zarr"),
                    nominal_store=_join(store_root, "reproduce/stores/nominal.zarr"),
                    out=_join(store_root, "aggregate"),
                    **cluster,
                )
            )
        },
    }


def build_deployments(
    store_root: str | None = None,
    dask_address: str | None = None,
    nightly_cron: str = DEFAULT_NIGHTLY_CRON,
    timezone: str = "UTC",
    nightly_overrides: dict[str, Any] | None = None,
    workers: int | None = None,
) -> list[RunnerDeployment]:
    store_root = store_root or os.environ.get(STORE_ROOT_ENV) or DEFAULT_STORE_ROOT
    dask_address = dask_address or os.environ.get(DASK_ADDRESS_ENV) or None
    defaults = default_parameters(store_root, dask_address, None if dask_address else workers)
    if nightly_overrides:
        merged = {**defaults["generate-nightly"]["config"], **nightly_overrides}
        defaults["generate-nightly"]["config"] = parameters_for_form(GenerateConfig(**merged))
    return [
        generate.to_deployment(
            name="generate",
            parameters=defaults["generate"],
            description="Solve a campaign into a store (launch from the form).",
            tags=["mpc-data-factory"],
        ),
        generate_nightly.to_deployment(
            name="generate-nightly",
            parameters=defaults["generate-nightly"],
            schedule=Cron(nightly_cron, timezone=timezone),
            description=f"Tonight's campaign at '{nightly_cron}' ({timezone}).",
            tags=["mpc-data-factory"],
        ),
        sweep.to_deployment(
            name="sweep",
            parameters=defaults["sweep"],
            description="Sweep (M, m, n_q, learner, seed) from stored solves.",
            tags=["mpc-data-factory"],
        ),
        reproduce.to_deployment(
            name="reproduce",
            parameters=defaults["reproduce"],
            description="The paper's pipeline end to end.",
            tags=["mpc-data-factory"],
        ),
        aggregate.to_deployment(
            name="aggregate",
            parameters=defaults["aggregate"],
            description="On-policy relabel rounds (DAgger) from reproduce's stores.",
            tags=["mpc-data-factory"],
        ),
    ]


def serve_deployments(**kwargs) -> None:
    """Register every deployment with the Prefect API and run their flow runs here."""
    serve(*build_deployments(**kwargs), print_starting_message=True)


def _sigterm_as_ctrl_c(signum, frame) -> None:
    """SIGTERM (``kill``, ``docker stop``) stops ``serve`` the way Ctrl-C does.

    Prefect's runner forwards a SIGTERM to the flow-run processes, where it is raised as
    an exception wherever the main thread happens to be; measured, it landed in a Dask
    future's ``__del__`` (where exceptions are ignored) and the run went on solving to
    its end, then was labelled Cancelled. Ctrl-C reaches every process of the group (the
    flow runs and their Dask workers): they stop in seconds and the run ends Crashed,
    its unfinished chunks pending. So: the same SIGINT to the group when ``serve`` leads
    it (a container, a terminal job), else a KeyboardInterrupt here."""
    if os.getpgrp() == os.getpid():
        os.killpg(os.getpgrp(), signal.SIGINT)
    else:
        raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")


def serve_until_stopped(nightly_overrides: dict[str, Any] | None = None, **kwargs) -> None:
    """``mpc-factory serve``: SIGTERM stops it as Ctrl-C does, runs a dead serve left
    Running are reconciled first, then every deployment is served."""
    from flows.runs import reconcile_and_report

    signal.signal(signal.SIGTERM, _sigterm_as_ctrl_c)
    # Runs that a serve before this one executed and left Running when it died.
    reconcile_and_report(f"`mpc-factory serve` (pid {os.getpid()})", print, print)
    serve_deployments(nightly_overrides=nightly_overrides, **kwargs)
