"""Commands on one store, in this process: ``models``, ``info``, ``check``, ``migrate``,
``solve-local``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Column, Table

from flows.cli.errors import user_errors
from flows.cli.layering import SHOW_CONFIG, config_option, layered_config, require, show_if_asked
from flows.cli.options import OWN_PLANT, load_own_plant
from flows.cli.session import app, console, say
from plants.model import MODEL_HELP

STORE_ARGUMENT = typer.Argument(help="Store path or fsspec URL.")


@app.command()
@user_errors
def models(
    model: Annotated[list[str] | None, OWN_PLANT] = None,
) -> None:
    """List the registered plant models, and your own named with --model (repeatable)."""
    from plants.model import available_models, get_model

    registered = available_models()
    own = [name for name in model or () if name not in registered]
    for name in own:
        load_own_plant(name)
    table = Table(Column("name", no_wrap=True), "states", "inputs", "outputs", "parameters", "N", "dt")
    for name in [*registered, *own]:
        plant = get_model(name)
        table.add_row(
            name,
            ", ".join(plant.state_names),
            ", ".join(plant.input_names),
            ", ".join(plant.output_names),
            ", ".join(plant.param_names),
            str(plant.horizon),
            str(plant.dt),
        )
    console.print(table)


@app.command()
@user_errors
def info(store: Annotated[str, STORE_ARGUMENT], model: Annotated[str | None, OWN_PLANT] = None) -> None:
    """Show a store's campaign config and its pending / solved / failed counts."""
    from plants.model import is_registered
    from storage.store import TrajectoryStore

    handle = TrajectoryStore(store)
    # The config as stored: reading it needs no model, and imports no code it names.
    console.print_json(handle.attrs["campaign_config"])
    stored = handle.spec.model
    load_own_plant(model)
    if model is not None and model != stored:
        say(f"--model {model!r} is not this store's plant ({stored!r}); the store's plant is not loaded")
    elif not is_registered(stored):
        say(f"model {stored!r} is not loaded here (a store never imports code; --model {stored} loads it)")
    from flows.config import describe_chunks

    say(f"chunks: {describe_chunks(handle.n_scenarios, handle.chunk_size)}")
    console.print(handle.counts())


@app.command()
@user_errors
def migrate(
    source: Annotated[str, typer.Argument(help="Store of layout 1 (schema 3 and before); only read.")],
    target: Annotated[str, typer.Argument(help="New store path or URL; resumed if a migration to it was cut off.")],
) -> None:
    """Copy a store of the former layout (one file per chunk) into layout 2 (one shard per chunk)."""
    from storage.lease import StoreLease, refuse_if_held
    from storage.migrate import migrate_store

    refuse_if_held(source)  # a run writing the source would race the copy
    with StoreLease(target) as lease:
        handle = migrate_store(source, target, fence=lease.fence())
    console.print(f"chunks: {handle.n_chunks} of {handle.chunk_size} scenarios")
    console.print(handle.counts())


@app.command()
@user_errors
def check(
    store: Annotated[str, STORE_ARGUMENT],
    sample: Annotated[int, typer.Option(min=0, help="Solved scenarios re-simulated with scipy's Radau.")] = 8,
    tolerance: Annotated[
        float, typer.Option(min=0.0, help="Largest relative state / cost error of the re-simulation.")
    ] = 1e-3,
    seed: Annotated[int, typer.Option(help="Seed of the re-simulated sample.")] = 0,
    model: Annotated[str | None, OWN_PLANT] = None,
) -> None:
    """Integrity report of a store: config and schema, pending or partly written chunks,
    NaN / inf in solved scenarios, input bounds, and solved scenarios re-simulated from
    their stored inputs with an independent integrator. Exit code 1 if anything is wrong."""
    from storage.integrity import check_store

    load_own_plant(model)  # trusted, so the model checks run on the store that names it
    report = check_store(store, sample=sample, seed=seed, tolerance=tolerance)
    config = json.loads(report.campaign_config)
    say(
        f"store {report.url}: schema {report.schema_version}, model {config.get('model')!r}, "
        f"{config.get('n_scenarios')} scenarios in {report.n_chunks} chunks"
    )
    if report.counts:
        say(", ".join(f"{name} {count}" for name, count in report.counts.items()))
    if report.resimulated:
        worst_state = max(r.state_error for r in report.resimulated)
        worst_cost = max(r.cost_error for r in report.resimulated)
        say(
            f"re-simulated {len(report.resimulated)} solved scenarios with Radau: max relative "
            f"state error {worst_state:.2e}, cost error {worst_cost:.2e}"
        )
    for finding in report.findings:
        style = "red" if finding.severity == "error" else "yellow"
        console.print(
            f"{finding.severity}: {finding.what}: {finding.detail}",
            style=style,
            markup=False,
            highlight=False,
            soft_wrap=True,
        )
    console.print("OK" if report.ok else "DAMAGED: see the errors above", style="green" if report.ok else "red")
    if not report.ok:
        raise typer.Exit(1)


@app.command("solve-local")
@user_errors
def solve_local(
    ctx: typer.Context,
    store: Annotated[
        str | None,
        typer.Option(help="Store path or fsspec URL (created if missing); required unless --config sets it."),
    ] = None,
    n_scenarios: Annotated[int, typer.Option(help="Number of scenarios.")] = 48,
    seed: Annotated[int, typer.Option(help="Campaign seed.")] = 0,
    model: Annotated[str, typer.Option(help=MODEL_HELP)] = "parallel_reactor",
    nominal_w: Annotated[bool, typer.Option(help="Fix w at its nominal value.")] = False,
    horizon: Annotated[int | None, typer.Option(help="Horizon N (model default if unset).")] = None,
    chunk_size: Annotated[int, typer.Option(help="Scenarios per chunk.")] = 8,
    config: Annotated[
        Path | None, config_option("generate config (the campaign, store and chunk_size; no cluster is used)")
    ] = None,
    show_config: Annotated[bool, SHOW_CONFIG] = False,
) -> None:
    """Solve a campaign in this process, chunk by chunk (no Prefect, no Dask); resumes."""
    from flows.config import GenerateConfig
    from optimal_control.ocp import check_solver_options
    from storage.lease import StoreLease
    from storage.store import TrajectoryStore
    from tasks.solving import solve_chunk

    fields = layered_config(ctx, config)
    require(fields, ("store",))
    cfg = GenerateConfig(**fields)
    show_if_asked(cfg, show_config)
    spec = cfg.campaign
    check_solver_options(spec.nlp_solver, spec.ipopt_options, spec.fatrop_options)
    with StoreLease(cfg.store) as lease:  # one writer per store: a second run refuses, naming this one
        handle = TrajectoryStore.open_or_create(cfg.store, spec, cfg.chunk_size)
        pending = handle.pending_chunks()
        columns = (TextColumn("solving"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
        with Progress(*columns, console=console) as progress:
            bar = progress.add_task("chunks", total=len(pending))
            for chunk in pending:
                solve_chunk(handle.url, chunk, fence=lease.fence())  # stops if the lease was taken over
                progress.advance(bar)
    console.print(handle.counts())
