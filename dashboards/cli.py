"""``mpc-factory dashboard``: serve the Panel dashboard over the stores.

Registered by ``flows/cli.py`` as ``app.command("dashboard")(dashboard)``. Panel is
imported only when the command runs, so the other commands start as fast as before.
"""

from __future__ import annotations

from typing import Annotated

import typer

from flows.deploy_settings import DASHBOARD_PORT, STORE_ROOT_ENV

#: Origins whose websocket connections the server accepts. Any: the dashboard is
#: read-only, and behind docker's published port (or a proxy) the browser's host:port
#: is not the container's.
WEBSOCKET_ORIGIN = ["*"]


def dashboard(
    port: Annotated[
        int, typer.Option("--port", help="TCP port the dashboard listens on.")
    ] = DASHBOARD_PORT,
    address: Annotated[
        str,
        typer.Option(
            "--address",
            help="Address to bind: 127.0.0.1 for this machine only, 0.0.0.0 in a container.",
        ),
    ] = "127.0.0.1",
    store_root: Annotated[
        str | None,
        typer.Option(
            "--store-root",
            help=f"Directory (or fsspec URL) whose *.zarr stores are listed; "
            f"default ${STORE_ROOT_ENV}, else runs/.",
        ),
    ] = None,
    show: Annotated[
        bool, typer.Option("--show/--no-show", help="Open the dashboard in a browser.")
    ] = False,
) -> None:
    """Serve the campaign dashboard (status, solve times, inputs, dispersion, trajectories)."""
    import panel as pn

    from dashboards.app import create_app, store_root as resolve_root

    root = resolve_root(store_root)
    typer.echo(f"dashboard: stores under {root}, http://{address}:{port}/")
    pn.serve(
        lambda: create_app(root),
        port=port,
        address=address,
        show=show,
        websocket_origin=WEBSOCKET_ORIGIN,
        title="mpc-data-factory",
        threaded=False,
        start=True,
    )
