"""``mpc-factory dashboard``: serve the Panel dashboard over the stores and sweep results,
or (``--export report.html``) write its views to one self-contained HTML file.

Registered by ``flows/cli/__init__.py`` as ``app.command("dashboard")(dashboard)``. Panel is
imported only when the command runs, so the other commands start as fast as before.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from storage.settings import DASHBOARD_PORT, STORE_ROOT_ENV

#: Environment variable: host:port origins (space-separated) whose websocket connections
#: the dashboard accepts, as --allow-websocket-origin does.
WEBSOCKET_ORIGIN_ENV = "MPC_FACTORY_DASHBOARD_ORIGIN"


def own_origins(address: str, port: int) -> list[str]:
    """The origins of the dashboard's own page: where it listens, and for a loopback or
    all-interfaces bind, localhost and 127.0.0.1 (which a browser on this machine uses)."""
    if address in ("0.0.0.0", "", "::", "127.0.0.1", "localhost", "::1"):
        return [f"localhost:{port}", f"127.0.0.1:{port}"]
    return [f"{address}:{port}"]


def dashboard(
    port: Annotated[int, typer.Option("--port", help="TCP port the dashboard listens on.")] = DASHBOARD_PORT,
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
            help=f"Directory (or fsspec URL) under which *.zarr stores and sweep results "
            f"(directories holding sweep.zarr) are found, 3 levels deep; "
            f"default ${STORE_ROOT_ENV}, else runs/.",
        ),
    ] = None,
    show: Annotated[bool, typer.Option("--show/--no-show", help="Open the dashboard in a browser.")] = False,
    allow_websocket_origin: Annotated[
        list[str] | None,
        typer.Option(
            "--allow-websocket-origin",
            envvar=WEBSOCKET_ORIGIN_ENV,
            help="host:port a browser may load the dashboard from (repeatable); default: "
            "the dashboard's own address (localhost and 127.0.0.1 for a loopback or 0.0.0.0 "
            "bind). A page of any other origin cannot open its websocket.",
            show_default=False,
        ),
    ] = None,
    export: Annotated[
        Path | None,
        typer.Option(
            "--export",
            help="Write every view to this self-contained HTML file (no server; opens in any "
            "browser without network) and exit.",
            dir_okay=False,
        ),
    ] = None,
    store: Annotated[
        str | None,
        typer.Option(
            "--store",
            help="With --export: the campaign shown, as listed under the root "
            "(e.g. stores/train.zarr); default the first.",
        ),
    ] = None,
    results: Annotated[
        str | None,
        typer.Option("--results", help="With --export: the sweep results shown (e.g. results); default the first."),
    ] = None,
    baselines: Annotated[
        str | None,
        typer.Option(
            "--baselines",
            help="With --export: the baselines stage shown (a directory holding baselines.zarr, e.g. baselines); "
            "default the first.",
        ),
    ] = None,
    model: Annotated[
        list[str] | None,
        typer.Option(
            "--model",
            help="Your own plant (module:attr) that stores under the root name, to import for their views "
            "(repeatable); a store alone never imports code. Registered plants need no flag.",
            show_default=False,
        ),
    ] = None,
) -> None:
    """Serve the dashboard: campaign, controllers, trajectory explorer, learning and trade-off views."""
    from dashboards.catalog import store_root as resolve_root

    _trust_models(model or [])
    root = resolve_root(store_root)
    if export is not None:
        _export(export, root, store=store, results=results, baselines=baselines)
        return
    origins = list(allow_websocket_origin or own_origins(address, port))
    if "*" in origins:
        raise typer.BadParameter(
            "'*' would let any web page drive the dashboard; name the host:port origins",
            param_hint="--allow-websocket-origin",
        )
    _serve(root, address, port, origins, show)


def _trust_models(names: list[str]) -> None:
    from plants.model import get_model, trust_model

    for name in names:
        trust_model(name)  # named here by the user, as --model of generate does
        try:
            get_model(name)
        except ValueError as error:
            raise typer.BadParameter(str(error), param_hint="--model") from None


def _export(path: Path, root: str, **shown: str | None) -> None:
    """Every view of the stores under ``root`` in one HTML file; ``shown`` names which
    store, results and baselines the views show."""
    from dashboards.app import export_html

    try:
        written = export_html(path, root, **shown)
    except ValueError as error:
        raise typer.BadParameter(str(error), param_hint="--store / --results") from None
    typer.echo(f"dashboard: views of {root} written to {written}")


def _serve(root: str, address: str, port: int, origins: list[str], show: bool) -> None:
    # Bokeh's and Panel's scripts and stylesheets from this server, never a CDN, whatever
    # the environment says: the dashboard must work on a machine without internet.
    os.environ["BOKEH_RESOURCES"] = "server"
    import panel as pn

    from dashboards.app import create_app

    typer.echo(f"dashboard: stores under {root}, http://{address}:{port}/ (websocket origins: {', '.join(origins)})")
    pn.serve(
        lambda: create_app(root),
        port=port,
        address=address,
        show=show,
        websocket_origin=origins,
        title="mpc-data-factory",
        threaded=False,
        start=True,
    )
