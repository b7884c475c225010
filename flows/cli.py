"""The ``mpc-factory`` command line."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

app = typer.Typer(help="mpc-data-factory: learn output-feedback controllers from many OCP solves.",
                  no_args_is_help=True, add_completion=False)
console = Console()


@app.command()
def models() -> None:
    """List the registered plant models."""
    from control.model import available_models, get_model

    table = Table("name", "states", "inputs", "outputs", "parameters", "N", "dt")
    for name in available_models():
        plant = get_model(name)
        table.add_row(name, ", ".join(plant.state_names), ", ".join(plant.input_names),
                      ", ".join(plant.output_names), ", ".join(plant.param_names),
                      str(plant.horizon), str(plant.dt))
    console.print(table)


@app.command()
def info(store: Annotated[str, typer.Argument(help="Store path or fsspec URL.")]) -> None:
    """Show a store's campaign config and its pending / solved / failed counts."""
    from storage.store import TrajectoryStore

    handle = TrajectoryStore(store)
    console.print_json(handle.spec.to_json())
    console.print(f"chunks: {handle.n_chunks} of {handle.chunk_size} scenarios")
    console.print(handle.counts())


@app.command("solve-local")
def solve_local(
    store: Annotated[str, typer.Option(help="Store path or fsspec URL (created if missing).")],
    n_scenarios: Annotated[int, typer.Option(help="Number of scenarios.")] = 48,
    seed: Annotated[int, typer.Option(help="Campaign seed.")] = 0,
    model: Annotated[str, typer.Option(help="Registered model name.")] = "parallel_reactor",
    nominal_w: Annotated[bool, typer.Option(help="Fix w at its nominal value.")] = False,
    horizon: Annotated[Optional[int], typer.Option(help="Horizon N (model default if unset).")] = None,
    chunk_size: Annotated[int, typer.Option(help="Scenarios per chunk.")] = 8,
    config: Annotated[Optional[Path], typer.Option(help="JSON file with CampaignSpec fields.")] = None,
) -> None:
    """Solve a campaign in this process, chunk by chunk (no Prefect, no Dask); resumes."""
    from control.campaign import CampaignSpec
    from storage.store import TrajectoryStore
    from tasks.solving import solve_chunk

    fields = json.loads(config.read_text()) if config else {}
    fields.update(model=model, n_scenarios=n_scenarios, seed=seed, nominal_w=nominal_w)
    if horizon is not None:
        fields["horizon"] = horizon
    spec = CampaignSpec(**fields)
    handle = TrajectoryStore.open_or_create(store, spec, chunk_size)
    pending = handle.pending_chunks()
    columns = (TextColumn("solving"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console) as progress:
        bar = progress.add_task("chunks", total=len(pending))
        for chunk in pending:
            solve_chunk(handle.url, chunk)
            progress.advance(bar)
    console.print(handle.counts())


if __name__ == "__main__":
    app()
