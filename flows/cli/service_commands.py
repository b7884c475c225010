"""``mpc-factory serve``: declared here, so that ``--help`` and every other command start
without flows.deployments, which imports every flow (Prefect, Dask, the learners)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from flows.cli.options import DASK_ADDRESS, WORKERS
from flows.cli.session import app
from flows.deploy_settings import DEFAULT_NIGHTLY_CRON, DEFAULT_STORE_ROOT, STORE_ROOT_ENV


@app.command("serve")
def serve_command(
    store_root: Annotated[
        str | None,
        typer.Option(
            help=f"Root under which the deployments' default stores live (env {STORE_ROOT_ENV}; "
            f"default: {DEFAULT_STORE_ROOT})."
        ),
    ] = None,
    dask_address: Annotated[str | None, DASK_ADDRESS] = None,
    nightly_cron: Annotated[str, typer.Option(help="Cron schedule of generate-nightly.")] = DEFAULT_NIGHTLY_CRON,
    timezone: Annotated[str, typer.Option(help="Timezone of the nightly schedule (IANA name).")] = "UTC",
    nightly_config: Annotated[
        Path | None,
        typer.Option(help="JSON file of GenerateConfig fields for the nightly campaign (store may contain {date})."),
    ] = None,
    workers: Annotated[int | None, WORKERS] = None,
) -> None:
    """Register and serve the deployments of every flow (generate, generate-nightly, sweep,
    reproduce, aggregate) with the Prefect API at PREFECT_API_URL; runs execute in this process."""
    from flows.deployments import serve_until_stopped

    serve_until_stopped(
        nightly_overrides=json.loads(nightly_config.read_text()) if nightly_config else None,
        store_root=store_root,
        dask_address=dask_address,
        nightly_cron=nightly_cron,
        timezone=timezone,
        workers=workers,
    )
