"""The pipelines: ``reproduce`` (the main job) and ``aggregate`` (on-policy data)."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from flows.cli.errors import user_errors
from flows.cli.generate_command import with_prefect
from flows.cli.layering import SHOW_CONFIG, check_cluster, config_option, layered_config, show_if_asked
from flows.cli.options import CLUSTER, DASK_ADDRESS, WORKERS, ClusterKind
from flows.cli.progress import live_progress
from flows.cli.session import app
from flows.cli.signals import resumable
from flows.cli.tables import print_aggregate_summary, print_reproduce_summary
from plants.model import MODEL_HELP


class Scale(StrEnum):
    quick = "quick"
    paper = "paper"


@app.command()
@user_errors
def reproduce(
    ctx: typer.Context,
    scale: Annotated[
        Scale,
        typer.Option(
            help="quick: minutes on 2 cores (the reactor: n_q 200, n_v 60); paper: n_q 500, n_v 100, 3 forest seeds; "
            "each plant declares its own sizes."
        ),
    ] = Scale.quick,
    out: Annotated[Path, typer.Option(help="Output directory: stores, results, report.md, controllers.")] = Path(
        "runs/reproduce"
    ),
    model: Annotated[str, typer.Option(help=MODEL_HELP)] = "parallel_reactor",
    workers: Annotated[int | None, WORKERS] = None,
    dask_address: Annotated[str | None, DASK_ADDRESS] = None,
    n_q: Annotated[
        int | None, typer.Option(min=2, help="Training scenarios.", show_default="the plant's at this scale")
    ] = None,
    n_v: Annotated[
        int | None, typer.Option(min=2, help="Validation scenarios.", show_default="the plant's at this scale")
    ] = None,
    baselines: Annotated[
        bool,
        typer.Option(
            "--baselines/--no-baselines",
            help="Also run every controller (replays, nominal and CE output NMPC, learned with and without the "
            "clock, the paper's nominal learner) on the validation cloud: one more table and figure in the "
            "report. The NMPCs solve on line (paper scale: tens of minutes per worker).",
        ),
    ] = False,
    baselines_every: Annotated[int, typer.Option(min=1, help="K: steps between the baselines' NMPC re-solves.")] = 10,
    dropout_rate: Annotated[
        float,
        typer.Option(
            min=0.0,
            max=0.5,
            help="With --baselines: also every controller that reads outputs with each reading lost at this "
            "rate (held: the last input again), one more table in the report; 0: not run.",
        ),
    ] = 0.0,
    deployable_classes: Annotated[
        bool,
        typer.Option(
            "--deployable-classes/--deployable-regresses",
            help="Snap the deployable controller's inputs to the plant's input classes, per input (its "
            "bang-bang values), or regress u (the default, the design chosen on the reactor).",
        ),
    ] = False,
    cluster: Annotated[ClusterKind | None, CLUSTER] = None,
    config: Annotated[
        Path | None, config_option("reproduce config (scale, out, model, horizon, M, m_values, n_q, n_v, ...)")
    ] = None,
    show_config: Annotated[bool, SHOW_CONFIG] = False,
) -> None:
    """The main job: the paper's pipeline end to end (campaigns, sweep over m, report).

    Without PREFECT_API_URL it runs on Prefect's temporary local server.
    """
    from flows.reproduce import ReproduceConfig
    from flows.reproduce import reproduce as reproduce_flow

    cfg = ReproduceConfig(**layered_config(ctx, config))
    show_if_asked(cfg, show_config)
    check_cluster(cfg)
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out: {out} is a file; give a directory (created if missing)")
    with resumable("reproduce", lambda: f"run the same command to resume (stores under {out}/stores)"):
        with with_prefect("reproduce"), live_progress():
            summary = reproduce_flow(cfg)
    print_reproduce_summary(summary, cfg)


def _reproduce_stores(fields: dict) -> dict:
    """--stores DIR stands for the three stores reproduce writes there."""
    fields = dict(fields)
    root = fields.pop("stores", None)
    if root is not None:
        for name in ("train", "ideal", "nominal"):
            fields[f"{name}_store"] = str(Path(root) / f"{name}.zarr")
    return fields


@app.command()
@user_errors
def aggregate(
    ctx: typer.Context,
    stores: Annotated[
        Path,
        typer.Option(help="Directory holding train.zarr, ideal.zarr and nominal.zarr (the stores reproduce writes)."),
    ] = Path("runs/reproduce/stores"),
    out: Annotated[Path, typer.Option(help="Output directory: relabel stores, aggregate.zarr, aggregate.md.")] = Path(
        "runs/aggregate"
    ),
    rounds: Annotated[int, typer.Option(min=0, max=50, help="Relabel rounds after round 0.")] = 3,
    seeds: Annotated[list[int], typer.Option("--seed", min=0, help="Learner seed (repeat for several).")] = [0],  # noqa: B006 - only read
    cloud_size: Annotated[int, typer.Option(min=1, help="Scenarios the controller runs on per round.")] = 50,
    switch_stride: Annotated[int, typer.Option(min=1, help="Steps between relabel switch times.")] = 25,
    relabel_samples: Annotated[
        int | None,
        typer.Option(min=1, help="Samples per relabel from its switch on.", show_default="m, the paper's harvest"),
    ] = None,
    relabel_starts: Annotated[
        str,
        typer.Option(
            help="continuation (the controller's own inputs) or continuation_and_guesses (then the campaign's "
            "initial guesses; about twice the solve time)."
        ),
    ] = "continuation_and_guesses",
    window: Annotated[
        int | None, typer.Option("--M", min=0, help="Observation window M.", show_default="the plant's (reactor 10)")
    ] = None,
    samples: Annotated[
        int | None,
        typer.Option(
            "--m",
            min=1,
            help="Samples per trajectory and per relabel, m.",
            show_default="the plant's largest swept m (reactor 200)",
        ),
    ] = None,
    n_q: Annotated[
        int | None, typer.Option(min=1, help="Round 0's training scenarios.", show_default="all solved")
    ] = None,
    learner: Annotated[
        str | None,
        typer.Option(help="Learner fitted every round.", show_default="the plant's (reactor rf_classifier)"),
    ] = None,
    workers: Annotated[int | None, WORKERS] = None,
    dask_address: Annotated[str | None, DASK_ADDRESS] = None,
    cluster: Annotated[ClusterKind | None, CLUSTER] = None,
    config: Annotated[
        Path | None,
        config_option("aggregate config (train_store, ideal_store, nominal_store, out, rounds, seeds, M, m, ...)"),
    ] = None,
    show_config: Annotated[bool, SHOW_CONFIG] = False,
) -> None:
    """On-policy data (DAgger): relabel the states the learned feedback visits, refit, evaluate.

    Resumes: the same command finds each round's relabel store and solves only what is pending.
    """
    from flows.aggregate import aggregate as aggregate_flow

    cfg, stored_model = _aggregate_config(ctx, config, show_config)
    resume = f"run the same command to resume (relabel stores under {Path(cfg.out)}/stores)"
    with resumable("aggregate", lambda: resume), with_prefect("aggregate"), live_progress():
        summary = aggregate_flow(cfg)
    print_aggregate_summary(summary, cfg, stored_model)


def _aggregate_config(ctx: typer.Context, config: Path | None, show_config: bool):
    """The command's AggregateConfig with the plant's defaults filled in, and the plant of its
    training store; a missing or damaged store says so before any run."""
    from flows.aggregate import AggregateConfig, with_plant_defaults
    from storage.store import TrajectoryStore

    cfg = AggregateConfig(
        **layered_config(ctx, config, rename={"window": "M", "samples": "m"}, expand=_reproduce_stores)
    )
    show_if_asked(cfg, show_config)
    check_cluster(cfg)
    for name in ("train_store", "ideal_store", "nominal_store"):
        TrajectoryStore(getattr(cfg, name))
    stored_model = TrajectoryStore(cfg.train_store).spec.model
    return with_plant_defaults(cfg, stored_model), stored_model
